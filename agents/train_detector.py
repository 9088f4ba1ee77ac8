"""Train the neural delay-attack detector (a GRU, torch) on simulated attacks of the realistic family.

    python -m agents.train_detector [--out results/neural_detector/model.npz] [--seed 0] [--hold-out replay]

Simulates ``--episodes`` runs of ``--steps`` steps of the realistic family (human driver, sensor noise after
the channel) under a mixture of the leaderboard's attack families (Table I step delays, ramp, random,
intermittent, replay, beyond-N, the ramps the stress test's search finds strongest, a quarter of the runs
without attack; 3 of the 20 simulation groups with the cruise controller engaged at 10, 30 or 60 s), from
training seeds (:data:`TRAIN_SEED` on) that never meet the leaderboard's or the stress test's (checked by
``experiments.seeds.check_disjoint`` in the tests and before the report ranks a model). The
network (:mod:`detectors.neural`: a 16-step window of ``[e_t, y_t - ref, u_{t-1}]``) learns the per-step
probability that the attack has started (binary cross-entropy on ``t >= onset``). The options below were
measured and are off by default (``docs/learned_detectors.md``): ``--lag-differences D`` adds the features
``|y_t - y_{t-d}|``, d = 1 ... D; ``--loop-bank D`` adds the per-delay CUSUMs ``log(1 + S_d)`` of
:mod:`detectors.loop_bank`; ``--onset-weight W`` weights the loss of the first ``--onset-steps`` attacked
steps of each run by W; ``--objective cusum`` trains per-step evidence summed by Page's CUSUM;
``--objective distill`` regresses the logit on the learned bank's statistic (:mod:`detectors.learned_bank`,
minus :data:`DISTILL_CENTRE`, clipped to :data:`DISTILL_RANGE`; mean squared error), a student of a
teacher that reaches the bound. ``python -m experiments.select_detector`` compares trained candidates on
seeds of their own. Deterministic for a seed (one torch thread, deterministic algorithms).
Writes the model (``.npz`` with its config: command, seeds, families, cost, loss curve) and prints the
training throughput.

Retrain the shipped model (``load_detector("neural")``) with
``python -m agents.train_detector --out detectors/models/neural_gru.npz``.
"""

from __future__ import annotations

import math
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from delay_env import (
    IntermittentDelay,
    MixtureSchedule,
    NoAttack,
    RampDelay,
    RandomDelay,
    ReplayAttack,
    StepDelay,
    cruise_control,
    paper,
    simulate,
)
from delay_env.arguments import (
    command_parser,
    non_negative_int,
    positive_float,
    positive_int,
    progress_disabled,
    provenance,
    run_command,
)
from delay_env.attacks import DelaySchedule
from delay_env.plant import PAPER_SPEED, family_loop
from delay_env.population import POPULATIONS, train_seeds
from delay_env.validation import integer, probability
from detectors.learned_bank import LearnedBankDetector
from detectors.neural import GRUModel, detector_features

#: First training seed; seed ``s`` of the command draws its data from ``TRAIN_SEED + 1000 s + group``. The
#: leaderboard's scenario seeds are below 1000 and the stress test's in 10 ... 50 million.
TRAIN_SEED = 90_000_000
#: Attack families of the training mixture: the leaderboard's scenario names, and "stress", the schedules the
#: stress test's black-box search finds strongest (ramps to 5 ... 20 steps at one step every 1 ... 10 steps,
#: ``docs/stress_test.md``); ``--hold-out`` removes some.
ATTACK_FAMILIES = ("table1", "ramp", "random", "intermittent", "replay", "beyond-N", "stress")
NO_ATTACK_SHARE = 0.25
#: Steps after which the cruise controller engages in the closed-loop share of the runs (drawn per group).
CLOSING_STEPS = (100, 300, 600)
VALIDATION_EPISODES = 256
#: Steps of features the GRU reads per step (:func:`detectors.neural.stack_window`): the last 1.6 s, longer
#: than Table I's delays, so that comparing ``y`` with the inputs of the delays in question is one linear map.
WINDOW = 16


def onset_weights(label: np.ndarray, weight: float, steps: int) -> np.ndarray:
    """Per-step loss weights (n, T): ``weight`` on the first ``steps`` attacked steps of each run (where a
    detector's speed is decided), 1 elsewhere."""
    since_onset = np.cumsum(label, axis=1)  # 1 at the onset, 2 one step later, ...; 0 before
    return np.where((label > 0) & (since_onset <= steps), weight, 1.0).astype(np.float32)


def segment_loss(logit, label, generator, max_length: int, per_run: int):
    """The "cusum" objective: the logits are per-step evidence, and the sum over a segment is trained as the
    logit of "attacked from the segment's start" against "clean" (balanced cross-entropy), so that it
    approximates the segment's log likelihood ratio. Per run, ``per_run`` segments from the onset (lengths
    uniform on 1 ... ``max_length``, cut at the horizon) and ``per_run`` clean ones before it."""
    import torch

    n_runs, n_steps = logit.shape
    attacked = label.any(dim=1)
    onset = torch.where(attacked, label.argmax(dim=1), torch.full((n_runs,), n_steps))
    total = torch.nn.functional.pad(torch.cumsum(logit, dim=1), (1, 0))  # total[:, k] = sum of steps < k

    def lengths():
        return torch.randint(1, max_length + 1, (n_runs, per_run), generator=generator)

    start = onset[:, None].expand(-1, per_run).clamp(max=n_steps)
    end = torch.minimum(start + lengths(), torch.tensor(n_steps))
    evidence_attacked = (total.gather(1, end) - total.gather(1, start))[attacked]
    length = torch.minimum(lengths(), onset[:, None])
    clean_start = (torch.rand((n_runs, per_run), generator=generator) * (onset[:, None] - length + 1)).floor().long()
    evidence_clean = total.gather(1, clean_start + length) - total.gather(1, clean_start)
    softplus = torch.nn.functional.softplus
    return softplus(-evidence_attacked).mean() + softplus(evidence_clean).mean()


def attack_schedules(n_steps: int, hold_out: Sequence[str] = ()) -> dict[str, DelaySchedule]:
    """The training attack of each family of :data:`ATTACK_FAMILIES` not in ``hold_out``, onsets uniform
    on [50, n_steps - 1]; the parameters are those of the leaderboard's scenarios (``experiments.board.suite``)
    and of the stress test's strongest CMA-ES schedules (``docs/data/stress_test.json``)."""
    onsets = (50, n_steps - 1)
    searched = tuple(RampDelay(1, level, every, onsets) for level in (5, 10, 15, 20) for every in (1, 3, 10))
    families = {
        "table1": MixtureSchedule(tuple(StepDelay(d, onsets) for d in paper.TABLE1_DELAYS),
                                  (1.0,) * len(paper.TABLE1_DELAYS)),
        "ramp": RampDelay(1, 10, 50, onsets),
        "random": RandomDelay(1, 10, 0.05, onsets),
        "intermittent": IntermittentDelay(10, 1, 20, 80, onsets),
        "replay": ReplayAttack(50, onsets),
        "beyond-N": MixtureSchedule((StepDelay(15, onsets), StepDelay(20, onsets)), (1.0, 1.0)),
        "stress": MixtureSchedule(searched, (1.0,) * len(searched)),
    }
    unknown = sorted(set(hold_out) - set(families))
    if unknown:
        raise ValueError(f"hold_out must name families of {ATTACK_FAMILIES}, got {unknown}")
    kept = {name: s for name, s in families.items() if name not in hold_out}
    if not kept:
        raise ValueError("hold_out removes every attack family")
    return kept


def training_mixture(n_steps: int, hold_out: Sequence[str] = ()) -> MixtureSchedule:
    """The attack mixture: every kept family with equal weight, and :data:`NO_ATTACK_SHARE` clean runs."""
    families = attack_schedules(n_steps, hold_out)
    weights = [(1.0 - NO_ATTACK_SHARE) / len(families)] * len(families)
    return MixtureSchedule((*families.values(), NoAttack()), (*weights, NO_ATTACK_SHARE))


def training_seeds(seed: int, groups: int) -> list[int]:
    """The data seeds of training seed ``seed``: one per simulation group."""
    integer("seed", seed, minimum=0)
    if groups > 1000:
        raise ValueError(f"at most 1000 groups per seed, got {groups}")
    return [TRAIN_SEED + 1000 * seed + group for group in range(groups)]


@dataclass(frozen=True)
class Data:
    features: np.ndarray  # (n, T, F) float32, standardised
    label: np.ndarray  # (n, T) float32: 1 from the onset on (distill: the clipped bank statistic)
    mean: np.ndarray
    std: np.ndarray


#: What the network is trained for (``--objective``).
OBJECTIVES = ("posterior", "cusum", "distill")
#: The "distill" objective's target: the learned bank's statistic minus this, clipped to the range.
DISTILL_CENTRE, DISTILL_RANGE = 12.0, (-6.0, 8.0)


def check_onset_weight(objective: str, onset_weight: float) -> None:
    """Raise ValueError for an onset weight other than 1 with an objective that would ignore it."""
    if objective != "posterior" and onset_weight != 1.0:
        raise ValueError(f"onset_weight weights the posterior objective's cross-entropy only; the {objective} "
                         f"objective would ignore it, got onset_weight={onset_weight!r}")


def simulate_data(seeds: Sequence[int], episodes: int, n_steps: int, *, hold_out: Sequence[str] = (),
                  closed_loop_share: float = 0.15, lags: int = 0, loop_bank: int = 0, mean=None, std=None,
                  distill: bool = False, population: str | None = None) -> Data:
    """Simulate ``episodes`` runs split over ``seeds`` (one group each; the last groups with the cruise
    controller engaged at :data:`CLOSING_STEPS`); features standardised by ``mean``/``std`` (default: their own);
    with ``population`` every run draws its own loop from :data:`delay_env.population.POPULATIONS` of it."""
    plant = cruise_control()
    schedule = training_mixture(n_steps, hold_out)
    sizes = np.diff(np.linspace(0, episodes, len(seeds) + 1).round().astype(int))
    closed_groups = round(closed_loop_share * len(seeds))
    features, labels = [], []
    bank = LearnedBankDetector() if distill else None  # the teacher
    for group, (seed, size) in enumerate(zip(seeds, sizes, strict=True)):
        if size == 0:
            continue
        closing = None if group < len(seeds) - closed_groups else CLOSING_STEPS[group % len(CLOSING_STEPS)]
        controller, noise_after_channel = family_loop("realistic", closed_loop_from=closing)
        traj = simulate(plant, controller, schedule, int(size), n_steps, seed, noise_after_channel=noise_after_channel,
                        population=POPULATIONS[population] if population else None)
        features.append(detector_features(plant, traj.u, traj.y, PAPER_SPEED, lags, loop_bank))
        if bank is None:
            labels.append(np.arange(n_steps)[None, :] >= traj.onset[:, None])
        else:  # the bank's statistic as a logit around its threshold, clipped
            labels.append(np.clip(bank.run(traj.u, traj.y).statistic - DISTILL_CENTRE, *DISTILL_RANGE))
    raw = np.concatenate(features)
    if mean is None:
        mean, std = raw.reshape(-1, raw.shape[2]).mean(axis=0), raw.reshape(-1, raw.shape[2]).std(axis=0)
    standardised = ((raw - mean) / std).astype(np.float32)
    return Data(standardised, np.concatenate(labels).astype(np.float32), mean, std)


def build_network(n_features: int, hidden: int, window: int = 1, windowed: int | None = None):
    """The torch network: the GRU over each step's input (the first ``windowed`` of the ``n_features``
    features over the window, then the others: :func:`detectors.neural.gru_inputs`), and a linear head giving
    the logit."""
    windowed = n_features if windowed is None else windowed
    import torch

    class Network(torch.nn.Module):
        def __init__(self) -> None:
            super().__init__()
            self.gru = torch.nn.GRU(windowed * window + n_features - windowed, hidden, batch_first=True)
            self.head = torch.nn.Linear(hidden, 1)

        def forward(self, x):
            inputs = torch.cat([torch_window(x[..., :windowed], window), x[..., windowed:]], dim=-1)
            return self.head(self.gru(inputs)[0])[..., 0]

    return Network()


def torch_window(x, window: int):
    """:func:`detectors.neural.stack_window` in torch: (n, T, F) -> (n, T, F window), newest first."""
    import torch

    if window == 1:
        return x
    padded = torch.nn.functional.pad(x, (0, 0, window - 1, 0))  # zeros before the first step
    lagged = padded.unfold(1, window, 1).flip(-1)  # (n, T, F, window), lag 0 first
    return lagged.transpose(2, 3).reshape(x.shape[0], x.shape[1], -1)


def export(network, mean: np.ndarray, std: np.ndarray, config: dict) -> GRUModel:
    """The numpy model of a trained network (float64 copies of its parameters)."""
    gru, head = network.gru, network.head
    arrays = {name: getattr(gru, f"{name}_l0").detach().double().numpy().copy()
              for name in ("weight_ih", "weight_hh", "bias_ih", "bias_hh")}
    return GRUModel(**arrays, head_weight=head.weight.detach().double().numpy()[0].copy(),
                    head_bias=np.asarray(float(head.bias.detach()[0])), feature_mean=np.asarray(mean, float),
                    feature_std=np.asarray(std, float), config=config)


def train(*, seed: int = 0, episodes: int = 8000, n_steps: int = 1000, iterations: int = 3000, hidden: int = 64,
          batch: int = 64, learning_rate: float = 3e-3, hold_out: Sequence[str] = (), closed_loop_share: float = 0.15,
          window: int = WINDOW, lags: int = 0, loop_bank: int = 0, onset_weight: float = 1.0, onset_steps: int = 20,
          objective: str = "posterior", segment_steps: int = 64, command: str = "",
          progress: bool = True, population: str | None = None) -> GRUModel:
    """Simulate the training data, train the GRU, return the model (its ``config`` records how)."""
    import torch
    from tqdm import tqdm

    integer("episodes", episodes, minimum=1)
    integer("n_steps", n_steps, minimum=60)
    integer("iterations", iterations, minimum=1)
    integer("hidden", hidden, minimum=1)
    integer("batch", batch, minimum=1)
    integer("window", window, minimum=1)
    integer("lags", lags, minimum=0)
    integer("loop_bank", loop_bank, minimum=0)
    integer("onset_steps", onset_steps, minimum=1)
    if not (math.isfinite(onset_weight) and onset_weight > 0):
        raise ValueError(f"onset_weight must be a finite number > 0, got {onset_weight!r}")
    probability("closed_loop_share", closed_loop_share)
    if objective not in OBJECTIVES:
        raise ValueError(f"objective must be one of {OBJECTIVES}, got {objective!r}")
    check_onset_weight(objective, onset_weight)
    distill = objective == "distill"
    integer("segment_steps", segment_steps, minimum=1)
    if population is not None and population not in POPULATIONS:
        raise ValueError(f"population must be one of {sorted(POPULATIONS)}, got {population!r}")
    # 20 training groups, one validation group
    seeds = train_seeds(seed, 21) if population else training_seeds(seed, 21)
    start = time.perf_counter()
    data = simulate_data(seeds[:20], episodes, n_steps, hold_out=hold_out, closed_loop_share=closed_loop_share,
                         lags=lags, loop_bank=loop_bank, distill=distill, population=population)
    validation = simulate_data(seeds[20:], VALIDATION_EPISODES, n_steps, hold_out=hold_out, closed_loop_share=0.0,
                               lags=lags, loop_bank=loop_bank, mean=data.mean, std=data.std, distill=distill,
                               population=population)
    windowed = data.features.shape[2] - lags - loop_bank  # the car: n_y = 1
    simulated = time.perf_counter() - start

    torch.manual_seed(seed)
    torch.use_deterministic_algorithms(True)
    threads = torch.get_num_threads()
    torch.set_num_threads(1)  # the same parameters on every machine
    try:
        network = build_network(data.features.shape[2], hidden, window, windowed)
        optimiser = torch.optim.Adam(network.parameters(), lr=learning_rate)
        schedule = torch.optim.lr_scheduler.CosineAnnealingLR(optimiser, iterations)
        x, label = torch.from_numpy(data.features), torch.from_numpy(data.label)
        weight = torch.from_numpy(onset_weights(data.label, onset_weight, onset_steps))
        x_val, label_val = torch.from_numpy(validation.features), torch.from_numpy(validation.label)
        generator = torch.Generator().manual_seed(seed)
        if objective == "posterior":
            loss_fn = torch.nn.functional.binary_cross_entropy_with_logits
        elif distill:
            def loss_fn(logit, target, weight=None):  # weight: 1 (onset_weight is refused above)
                return torch.nn.functional.mse_loss(logit, target)
        else:
            validation_generator = torch.Generator()

            def loss_fn(logit, label, weight=None, generator=generator):
                return segment_loss(logit, label, generator, segment_steps, 8)
        curve = []
        bar = tqdm(range(iterations), desc="training", unit="it", disable=progress_disabled(progress))
        for it in bar:
            rows = torch.randint(0, x.shape[0], (batch,), generator=generator)
            loss = loss_fn(network(x[rows]), label[rows], weight=weight[rows])
            optimiser.zero_grad()
            loss.backward()
            torch.nn.utils.clip_grad_norm_(network.parameters(), 1.0)
            optimiser.step()
            schedule.step()
            if (it + 1) % max(iterations // 20, 1) == 0 or it + 1 == iterations:
                with torch.no_grad():
                    if objective != "cusum":
                        val = float(loss_fn(network(x_val), label_val))
                    else:
                        validation_generator.manual_seed(seed + 1)
                        val = float(loss_fn(network(x_val), label_val, generator=validation_generator))
                curve.append([it + 1, round(float(loss.detach()), 5), round(val, 5)])
                bar.set_postfix(loss=f"{float(loss.detach()):.4f}", validation=f"{val:.4f}")
    finally:
        torch.set_num_threads(threads)
    seconds = time.perf_counter() - start
    config = {"command": command, "seed": seed, "data_seeds": seeds, "episodes": episodes, "steps": n_steps,
              "iterations": iterations, "hidden": hidden, "window": window, "windowed_features": windowed,
              "lag_differences": lags, "loop_bank": loop_bank, "onset_weight": onset_weight,
              "onset_steps": onset_steps, "statistic": "cusum" if objective == "cusum" else "posterior",
              "objective": objective, "segment_steps": segment_steps,
              "batch": batch, "learning_rate": learning_rate,
              "families": sorted(attack_schedules(n_steps, hold_out)), "hold_out": sorted(hold_out),
              "no_attack_share": NO_ATTACK_SHARE, "closed_loop_share": closed_loop_share,
              "family": population or "realistic", **({"population": population} if population else {}),
              "ref": PAPER_SPEED,
              "features": ["innovation", "y - ref", "u_prev", *(f"|y - y(t-{d})|" for d in range(1, lags + 1)),
                           *(f"log(1 + S_{d})" for d in range(1, loop_bank + 1))],
              "simulation_seconds": round(simulated, 1), "training_seconds": round(seconds, 1),
              "loss_curve": curve, "torch": torch.__version__}
    return export(network, data.mean, data.std, config)


def main(argv: list[str] | None = None, *, prog: str | None = None) -> None:
    parser = command_parser(__doc__, prog=prog or "python -m agents.train_detector")
    parser.add_argument("--out", type=Path, default=Path("results/neural_detector/model.npz"), help="model file")
    parser.add_argument("--seed", type=non_negative_int, default=0, help="training seed (data and network)")
    parser.add_argument("--episodes", type=positive_int, default=8000, help="training runs")
    parser.add_argument("--steps", type=positive_int, default=1000, help="steps per training run (>= 60)")
    parser.add_argument("--iterations", type=positive_int, default=3000, help="optimiser steps")
    parser.add_argument("--hidden", type=positive_int, default=64, help="GRU units")
    parser.add_argument("--batch", type=positive_int, default=64, help="runs per optimiser step")
    parser.add_argument("--window", type=positive_int, default=WINDOW, help="steps of features per GRU step")
    parser.add_argument("--lag-differences", type=non_negative_int, default=0,
                        help="also the lag differences |y_t - y_{t-d}|, d = 1 ... D, as features (0: none)")
    parser.add_argument("--loop-bank", type=non_negative_int, default=0,
                        help="also the loop bank's per-delay CUSUMs log(1 + S_d), d = 1 ... D, as features (0: none)")
    parser.add_argument("--onset-weight", type=positive_float, default=1.0,
                        help="loss weight of the first --onset-steps attacked steps of a run (1: plain BCE)")
    parser.add_argument("--onset-steps", type=positive_int, default=20, help="steps weighted by --onset-weight")
    parser.add_argument("--objective", choices=OBJECTIVES, default="posterior",
                        help="posterior: per-step cross-entropy of 'attack started'; cusum: per-step evidence "
                             "whose segment sums are trained as log likelihood ratios, summed by Page's CUSUM; "
                             "distill: the logit regresses the learned bank's statistic (mean squared error)")
    parser.add_argument("--segment-steps", type=positive_int, default=64,
                        help="longest segment of the cusum objective")
    parser.add_argument("--hold-out", action="append", default=[], choices=ATTACK_FAMILIES,
                        help="attack family left out of training (repeatable), for generalisation tests")
    parser.add_argument("--population", choices=("population",),
                        help="draw every training run's loop from this population (its train seeds, "
                             "delay_env.population.TRAIN_SEEDS); default: the nominal realistic loop")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")
    args = parser.parse_args(argv)
    if args.steps < 60:
        parser.error(f"--steps: must be >= 60 (onsets start at step 50), got {args.steps}")
    try:
        check_onset_weight(args.objective, args.onset_weight)
    except ValueError as err:
        parser.error(f"--onset-weight: {err}")
    model = train(seed=args.seed, episodes=args.episodes, n_steps=args.steps, iterations=args.iterations,
                  hidden=args.hidden, batch=args.batch, window=args.window, lags=args.lag_differences,
                  loop_bank=args.loop_bank,
                  onset_weight=args.onset_weight, onset_steps=args.onset_steps,
                  hold_out=args.hold_out, objective=args.objective, segment_steps=args.segment_steps,
                  command=provenance("agents.train_detector", argv), progress=not args.no_progress,
                  population=args.population)
    path = model.save(args.out)
    c = model.config
    steps = c["iterations"] * c["batch"] * c["steps"]
    print(f"trained in {c['training_seconds']} s ({c['simulation_seconds']} s simulation; "
          f"{steps / max(c['training_seconds'] - c['simulation_seconds'], 1e-9):,.0f} run-steps/s of training); "
          f"validation loss {c['loss_curve'][-1][2]}; saved {path} ({path.stat().st_size / 1024:.0f} KB)")


if __name__ == "__main__":
    run_command(main, note="nothing was saved")
