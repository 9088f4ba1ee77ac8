"""Per-run random streams: run ``r`` of seed ``s`` draws the same numbers whatever the batch or chunk size."""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from delay_env.validation import integer

#: Independent stream per purpose, so that e.g. changing the attack does not change the noise.
STREAMS = {"attack": 0, "process": 1, "measurement": 2, "env": 3, "population": 4}


def run_generators(seed: int, n_runs: int, *, first_run: int = 0, stream: str = "attack") -> list[np.random.Generator]:
    """One ``numpy.random.Generator`` per run, keyed by ``(seed, run index, stream)``.

    Parameters
    ----------
    seed : non-negative integer seed of the experiment.
    n_runs : number of runs (generators) to create.
    first_run : global index of the first run, so that a chunk of runs gets the same streams as in one batch.
    stream : which purpose the numbers serve; one of ``STREAMS``.
    """
    seed = integer("seed", seed, minimum=0)
    n_runs = integer("n_runs", n_runs, minimum=0)
    first_run = integer("first_run", first_run, minimum=0)
    if stream not in STREAMS:
        raise ValueError(f"stream must be one of {sorted(STREAMS)}, got {stream!r}")
    key = STREAMS[stream]
    return [
        np.random.Generator(np.random.PCG64(np.random.SeedSequence(seed, spawn_key=(first_run + r, key))))
        for r in range(n_runs)
    ]


def stacked(rngs: Sequence[np.random.Generator], draw: str, shape: tuple[int, ...], **kwargs) -> np.ndarray:
    """Call ``getattr(rng, draw)(size=shape, **kwargs)`` for every run's generator; stack to (n_runs, *shape)."""
    if not rngs:
        return np.empty((0, *shape))
    return np.stack([getattr(rng, draw)(size=shape, **kwargs) for rng in rngs])
