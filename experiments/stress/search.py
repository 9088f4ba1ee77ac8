"""Black-box search for a stealthy schedule: CMA-ES (the ``cma`` package) over
:class:`~experiments.stress.attackers.PiecewiseSchedule`, scored by the common-random-numbers stealth on
training episodes (seeds disjoint from the evaluation's)."""

from __future__ import annotations

import numpy as np

from experiments.stress.attackers import PiecewiseSchedule
from experiments.stress.setting import Setting
from experiments.stress.stealth import NoAttack, episode_scores, rollout

#: Levels of the searched schedule.
SEGMENTS = 5


def search_schedule(setting: Setting, detector: str, threshold: float, *, seed: int, generations: int,
                    popsize: int, episodes: int, first_seed: int) -> tuple[PiecewiseSchedule, list[dict]]:
    """CMA-ES maximising the mean stealth over ``episodes`` training episodes seeded from ``first_seed``,
    started from the best constant delay on those episodes (generation 0 of the curve: that grid).

    Returns the best schedule found and the search curve: per generation, the episodes simulated so far
    (``steps``: environment steps) and the best and mean score of the population.
    """
    import cma

    seeds = range(first_seed, first_seed + episodes)
    clean = rollout(NoAttack(), setting, detector, threshold, seeds)
    top = setting.max_attack_delay

    def score(x) -> float:
        attacked = rollout(PiecewiseSchedule.decode(x, setting), setting, detector, threshold, seeds)
        return float(episode_scores(attacked, clean, setting).mean())

    # warm start: the best constant delay on the training episodes (a grid over the levels)
    grid = {level: score(np.append(np.full(SEGMENTS, level / top), 0.0)) for level in range(1, top + 1)}
    start = max(grid, key=grid.__getitem__)
    steps = len(grid) * episodes * setting.horizon
    best_x, best_score = np.append(np.full(SEGMENTS, start / top), 0.0), grid[start]
    curve = [{"generation": 0, "steps": steps, "best": best_score, "mean": float(np.mean(list(grid.values())))}]
    es = cma.CMAEvolutionStrategy(best_x, 0.15, {"bounds": [0.0, 1.0], "popsize": popsize, "seed": seed + 1,
                                                 "verbose": -9})
    for generation in range(generations):
        points = es.ask()
        scores = [score(x) for x in points]
        steps += len(points) * episodes * setting.horizon
        es.tell(points, [-s for s in scores])
        top = int(np.argmax(scores))
        if scores[top] > best_score:
            best_x, best_score = np.asarray(points[top]), scores[top]
        curve.append({"generation": generation + 1, "steps": steps, "best": best_score,
                      "mean": float(np.mean(scores))})
    return PiecewiseSchedule.decode(best_x, setting), curve
