"""Simulated human operators ("subjects"): the motor and timing parameters of one person.

The model is assembled from published human-performance results, not fitted to our loop:

- **Movement time, Fitts' law** (Fitts 1954, the Shannon form of MacKenzie 1992):
  ``MT = a + b * log2(D / W + 1)`` for a move of distance D to a target of width W. Pointing
  studies give a = 0-0.2 s and b = 0.1-0.25 s/bit; laparoscopic tool tasks sit at the slow end.
- **Endpoint scatter**: a move aimed at a target of width W ends with a standard deviation
  W / 4.133 (the "effective width" of Crossman and MacKenzie: 96 % of the hits inside W).
- **Trajectory shape**: minimum jerk (Flash and Hogan 1985), a bell-shaped speed profile,
  with a lateral via-point deviation of a few percent of the distance (curved paths).
- **Reaction time**: 0.18-0.30 s to a visual event (simple reaction times; Welford 1980).
- **Tremor**: physiological tremor at 8-12 Hz, 0.05-0.2 mm RMS at the tool tip for a
  surgeon's hand (Riviere et al. 2003 measured ~0.1 mm at microsurgery scales).
- **Hesitation and mistakes**: a pause before some steps and an occasional misaimed grasp
  (scatter x4), which the operator notices and corrects like a person would.
- **Closed-loop homing** near the target: the crossover model (McRuer and Jex 1967), a
  first-order loop ``omega_c / s * exp(-tau s)`` whose crossover at no extra delay follows from
  the same Fitts slope (Crossman and Goodeve 1963: exponential homing gives
  ``b = ln 2 / omega_c``); see :mod:`pipeline.operator.human` for what lag does to it.

Subjects are drawn from a seed. Training and evaluation subjects come from disjoint style
ranges (the recognition issue splits by subject, never by frame): evaluation subjects are
slower, hesitate more and tremble more than any training subject.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass

import numpy as np

SPLITS = ("train", "eval")

# (low, high) per style parameter and split; the two splits do not overlap on fitts_b,
# hesitation_p and tremor_m, so no evaluation subject moves like a training subject.
STYLE_RANGES = {
    "train": {"fitts_a": (0.05, 0.15), "fitts_b": (0.10, 0.16), "reaction_s": (0.18, 0.26),
              "tremor_m": (0.00005, 0.00012), "path_dev": (0.01, 0.04), "hesitation_p": (0.0, 0.12),
              "hesitation_s": (0.2, 0.8), "miss_p": (0.0, 0.06)},
    "eval": {"fitts_a": (0.08, 0.20), "fitts_b": (0.17, 0.24), "reaction_s": (0.20, 0.30),
             "tremor_m": (0.00013, 0.0002), "path_dev": (0.02, 0.05), "hesitation_p": (0.13, 0.25),
             "hesitation_s": (0.3, 1.2), "miss_p": (0.02, 0.08)},
}


@dataclass(frozen=True)
class Subject:
    """One simulated operator. Units: seconds, metres, probabilities per step."""

    name: str
    fitts_a: float          # s, Fitts intercept
    fitts_b: float          # s/bit, Fitts slope
    reaction_s: float       # s, visual reaction time
    tremor_m: float         # m RMS at the tool tip, 8-12 Hz
    path_dev: float         # lateral via-point deviation, sd as a fraction of the distance
    hesitation_p: float     # probability of a pause before a step
    hesitation_s: float     # s, mean pause
    miss_p: float           # probability that a grasp is misaimed (scatter x4)
    hand: int               # the tool that picks the peg up (0 or 1); the other receives it
    tremor_hz: float = 10.0

    def movement_time(self, distance: float, width: float) -> float:
        """Fitts' law (s) for a move of ``distance`` to a target of ``width`` (m)."""
        return self.fitts_a + self.fitts_b * math.log2(max(distance, 0.0) / max(width, 1e-6) + 1.0)

    @property
    def crossover_rad_s(self) -> float:
        """The crossover frequency at no extra delay, from the Fitts slope (Crossman-Goodeve)."""
        return math.log(2.0) / self.fitts_b

    def to_dict(self) -> dict:
        return asdict(self)


def draw_subject(seed: int, index: int, split: str = "eval") -> Subject:
    """Subject ``index`` of ``split`` for ``seed`` (the same arguments give the same person)."""
    if split not in SPLITS:
        raise ValueError(f"split must be one of {SPLITS}, got {split!r}")
    rng = np.random.default_rng(np.random.SeedSequence([int(seed), int(index), SPLITS.index(split), 0x5375626A]))
    ranges = STYLE_RANGES[split]
    values = {k: float(rng.uniform(lo, hi)) for k, (lo, hi) in ranges.items()}
    return Subject(name=f"{split}-{seed}-{index}", hand=int(rng.random() < 0.5),
                   tremor_hz=float(rng.uniform(8.0, 12.0)), **values)
