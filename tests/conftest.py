"""Session-wide test settings."""

import os

import pytest


@pytest.fixture(autouse=True, scope="session")
def _sb3_logs_in_pytest_temporary_directory(tmp_path_factory):
    """A model built in a test with SB3's default logger makes a log folder at every ``learn()``: keep it
    in pytest's temporary directory instead of ``/tmp``."""
    os.environ["SB3_LOGDIR"] = str(tmp_path_factory.mktemp("sb3_logs"))
