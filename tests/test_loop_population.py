"""The closed loop judged over a population of hard starts, not by one seed.

The loop is chaotic: one start flips with any change to it, so CI asks a statistical
question of a small population (the first 16 bags of ``soibag bench population``, four
of each paper object) and the benchmark asks it of 160.  Success is the simulator's
ground truth; a "bagged" the ground truth denies is never allowed.
"""

from __future__ import annotations

from concurrent.futures import ProcessPoolExecutor

from soibag.benchmarks.population import run_population


def test_the_loop_bags_at_least_15_of_16_hard_starts() -> None:
    with ProcessPoolExecutor(2) as pool:
        pop = run_population(16, executor=pool)
    assert len(pop.trials) == 16
    assert pop.successes >= 15, pop.to_markdown()
    assert pop.false_successes == 0, pop.to_markdown()
