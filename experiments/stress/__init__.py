"""The adversarial stress test: detectors at the board's calibrated operating point against an attacker suite,
scored by stealth relative to the same detector without attack (common random numbers)."""
