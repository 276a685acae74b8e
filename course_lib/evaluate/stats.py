"""How sure is a success rate? The Wilson interval, and the result every evaluation returns.

8 successes out of 10 is compatible with anything from 49 % to 94 %: a rate without its interval
invites reading noise as progress.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field


def wilson_interval(successes: int, n: int, z: float = 1.96) -> tuple[float, float]:
    """95 % (for ``z=1.96``) Wilson score interval of a success rate.

    Unlike the textbook ``p ± z·sqrt(p(1−p)/n)`` it stays inside [0, 1] and does not collapse to a
    zero width at 0/n or n/n, which matters for the small n of robot evaluations.
    """
    if n <= 0:
        raise ValueError("The Wilson interval needs at least one episode (n >= 1).")
    if not 0 <= successes <= n:
        raise ValueError(f"successes must be between 0 and n={n}, got {successes}.")
    p = successes / n
    denominator = 1 + z**2 / n
    centre = (p + z**2 / (2 * n)) / denominator
    half_width = z * math.sqrt(p * (1 - p) / n + z**2 / (4 * n**2)) / denominator
    return max(0.0, centre - half_width), min(1.0, centre + half_width)


@dataclass
class EvalResult:
    """Per-episode outcomes and the success rate with its 95 % Wilson interval."""

    successes: list[bool]
    seeds: list[int]
    success_rate: float
    interval: tuple[float, float]
    wall_s: float
    video_paths: list[str] = field(default_factory=list)

    def __str__(self) -> str:
        low, high = self.interval
        return (f"{sum(self.successes)}/{len(self.successes)} successes = {self.success_rate:.0%} "
                f"(95 % CI {low:.0%}–{high:.0%}), {self.wall_s:.0f} s")


SMOKE_NOTE = " (smoke scale: checks that the code runs; the number means nothing)"


def rate_text(summary: dict, scale: str | None = None) -> str:
    """``3/100 (1%–8%), 2 wrong cube``: a summary of episodes (successes, n, ci_low, ci_high, wrong_cube) as the
    course's tables print it; at smoke scale it says so, since a handful of episodes of an untrained model is noise."""
    text = f"{summary['successes']}/{summary['n']} ({summary['ci_low']:.0%}–{summary['ci_high']:.0%})"
    text += f", {summary['wrong_cube']} wrong cube" if summary.get("wrong_cube") else ""
    return text + (SMOKE_NOTE if scale == "smoke" else "")
