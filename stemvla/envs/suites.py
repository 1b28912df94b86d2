"""The standard LIBERO evaluation protocol constants, in one place (no simulator import needed).

Example:
    >>> SUITE_MAX_STEPS["libero_object"]
    280
"""

from __future__ import annotations

# max steps per episode (OpenVLA / openpi protocol; DESIGN.md section 5)
SUITE_MAX_STEPS: dict[str, int] = {
    "libero_spatial": 220,
    "libero_object": 280,
    "libero_goal": 300,
    "libero_10": 520,
    "libero_90": 400,
}
NUM_INIT_STATES = 50  # fixed init states per task
SETTLE_STEPS = 10  # no-op steps after each reset
