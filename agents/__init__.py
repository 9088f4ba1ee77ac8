"""stable-baselines3 attackers that learn delay schedules evading a detector (needs the ``rl`` extra)."""
