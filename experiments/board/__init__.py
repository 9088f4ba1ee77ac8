"""The detector benchmark leaderboard: scenario suite, chunked work, results cache, report."""
