"""Train the learned likelihood-ratio bank (:mod:`detectors.learned_bank`) on simulated training runs.

1. Simulate, from training seeds only (:func:`agents.train_detector.training_seeds`, disjoint from every
   board and selection seed): the attack mixture of the realistic family with the human driver (its clean
   steps train "no attack") and, for every delay d = 1 ... D, step attacks of d steps from an onset uniform
   on [150, 400] (500-step runs; their steps a = 0 ... A - 1 after the onset, and older ones, train
   "delay d, age a").
   The same with the cruise controller engaged from step :data:`CLOSING_STEP` (clean runs for "no attack",
   the step attacks for the delays; seed groups of their own) trains the closed-loop part. With
   ``--population population`` every run draws its own loop from the population's ranges, from its
   ``train`` seeds (:data:`delay_env.population.TRAIN_SEEDS`).
2. Least squares per hypothesis: each predictor ``o_t ~ N(W_h^T x_t, S_h)`` on its steps; in the closed
   loop one input predictor ``u_{t-1} ~ N(clip(c^T x_t, u_lo, u_hi), s)`` on the clean closed-loop steps
   (``u_lo``, ``u_hi``: the input's smallest and largest training value) and per hypothesis
   ``y_t ~ N(a_h^T x_t + b_h u_{t-1}, sigma_h^2)``.
3. The Gaussian likelihood of every hypothesis' steps, with the MLP ``phi`` added to the regressors (its
   weights in the heads start at 0, so training starts at the least-squares fit), by Adam; the last tenth
   of the runs of every group is held out and reports the validation log likelihood per step.

With ``--predictors mlp`` step 3 starts from scratch instead: every open-loop predictor's mean is a
linear readout of the MLP's features alone (``W_h`` is 0 on the window; ``phi`` and its readouts start
at random, the covariances at the identity, all trained by the same likelihood and kept whatever the
least-squares fit's validation likelihood), so a neural network learns what the least-squares fit gives in
the default mode. The closed loop's predictors stay the least-squares ones.

    python -m agents.train_learned_bank --out detectors/models/learned_bank.npz
    python -m agents.train_learned_bank --predictors mlp --hidden 128 --features 32 --iterations 30000 \\
        --lr 3e-3 --out MLP.npz
"""

from __future__ import annotations

import sys
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from agents.train_detector import training_mixture, training_seeds
from delay_env import cruise_control, simulate
from delay_env.arguments import (
    command_parser,
    non_negative_int,
    positive_float,
    positive_int,
    progress_disabled,
    provenance,
    run_command,
)
from delay_env.attacks import NoAttack, StepDelay
from delay_env.plant import PAPER_SPEED, family_loop
from delay_env.population import POPULATIONS, train_seeds
from detectors.learned_bank import CLOSED_WEIGHT, LearnedBankModel, closed_log_densities, observations, regressors

DEFAULTS = {"window": 24, "taus": [30, 150], "max_delay": 20, "ages": 40, "y_scale": 3.0, "u_scale": 2.0,
            "ref": PAPER_SPEED}
ONSETS, STEPS = (150, 400), 500
#: Step from which the cruise controller drives in the closed-loop training runs (before every onset).
CLOSING_STEP = 50
#: Least ``s`` of the closed loop's input predictor (scaled units). The controller's law is exact, so the
#: fitted variance is the ridge's bias (2e-11); that small, the ridge's bias on large closed-loop swings
#: (1e-4) would cost the closed-loop predictors hundreds of nats and hand the step to the open-loop ones.
INPUT_VARIANCE_FLOOR = 1e-6
#: ``--predictors``: the open-loop predictors' means start from least squares (``linear``) or are the MLP's
#: features read out per hypothesis, trained from scratch (``mlp``).
PREDICTORS = ("linear", "mlp")


def _steps(seed_group: int, schedule, runs: int, n_steps: int, config: dict, closed_loop_from: int | None = None):
    controller, noise_after_channel = family_loop("realistic", closed_loop_from=closed_loop_from)
    population = POPULATIONS[config["population"]] if config.get("population") else None
    traj = simulate(cruise_control(), controller, schedule, runs, n_steps, seed_group,
                    noise_after_channel=noise_after_channel, population=population)
    obs = observations(traj.y[..., 0], traj.u[..., 0], config)
    return obs, regressors(obs, config), traj.onset


def seed_groups(config: dict, seed: int) -> list[int]:
    """The data seeds: the open loop's groups first (nominal, then delay d at index d), the closed loop's from
    index ``21 + max_delay`` on; a population's from :data:`delay_env.population.TRAIN_SEEDS`."""
    groups = 2 * (21 + config["max_delay"])
    return train_seeds(seed, groups) if config.get("population") else training_seeds(seed, groups)


def hypothesis_steps(config: dict, seed: int, runs: int, older: int, rng: np.random.Generator,
                     closed: bool = False):
    """Per hypothesis h the (x, o) of its steps, split into training and validation (the last tenth of runs):
    ``{h: (x_train, o_train, x_val, o_val)}``; with ``closed`` those of the closed loop (the controller drives
    from :data:`CLOSING_STEP` on; its first step's ``u_{t-1}`` is the driver's and is left out)."""
    groups = seed_groups(config, seed)
    closing = CLOSING_STEP if closed else None
    if closed:
        groups = groups[21 + config["max_delay"]:]
    split = int(0.9 * runs)
    rows: dict[int, list] = {}
    nominal = NoAttack() if closed else training_mixture(1000)
    obs, x, onset = _steps(groups[0], nominal, runs // 2, 1000, config, closing)
    t = np.arange(1000)
    clean = (t[None, :] < onset[:, None]) & (t[None, :] >= max(config["window"], (closing or 0) + 1))
    train, val = clean.copy(), clean.copy()
    train[split // 2:], val[:split // 2] = False, False
    rows[0] = [x[train], obs[train], x[val], obs[val]]
    t = np.arange(STEPS)
    for d in range(1, config["max_delay"] + 1):
        obs, x, onset = _steps(groups[d], StepDelay(d, ONSETS), runs, STEPS, config, closing)
        age = t[None, :] - onset[:, None]
        for a in range(config["ages"] + 1):
            mask = (age == a) if a < config["ages"] else (age >= a)
            if a == config["ages"]:  # older onsets: ``older`` random steps per run
                keep = np.zeros_like(mask)
                for i in range(runs):
                    keep[i, rng.choice(np.flatnonzero(mask[i]), older, replace=False)] = True
                mask = keep
            train, val = mask.copy(), mask.copy()
            train[split:], val[:split] = False, False
            rows[1 + (d - 1) * (config["ages"] + 1) + a] = [x[train], obs[train], x[val], obs[val]]
    return rows


def least_squares(rows: dict, n_hypotheses: int, ridge: float = 1e-6):
    heads, covariances = [], []
    for h in range(n_hypotheses):
        x, o = rows[h][0], rows[h][1]
        w = np.linalg.solve(x.T @ x + ridge * len(x) * np.eye(x.shape[1]), x.T @ o)
        r = o - x @ w
        heads.append(w)
        covariances.append(r.T @ r / len(x))
    return np.stack(heads), np.stack(covariances)


def closed_least_squares(rows: dict, n_hypotheses: int, bounds: np.ndarray, ridge: float = 1e-6):
    """The closed loop's predictors: ``c``, ``s`` of the input on the nominal steps inside the input's range
    ``bounds`` (the saturated ones are explained by the clip), and per hypothesis ``(a_h, b_h)``,
    ``sigma_h^2`` of ``y`` given the regressors and the input (``s`` at least :data:`INPUT_VARIANCE_FLOOR`).
    Ridge regression: in the closed loop each past input is a function of the past output, so the columns
    are collinear."""
    def fit(x, target):
        w = np.linalg.solve(x.T @ x + ridge * len(x) * np.eye(x.shape[1]), x.T @ target)
        return w, float(np.mean((target - x @ w) ** 2))

    x, u = rows[0][0], rows[0][1][:, 1]
    inside = (u > bounds[0]) & (u < bounds[1])
    input_head, input_variance = fit(x[inside], u[inside])
    heads, variances = zip(*(fit(np.concatenate([rows[h][0], rows[h][1][:, 1:]], axis=1), rows[h][1][:, 0])
                             for h in range(n_hypotheses)), strict=True)
    return {"closed_heads": np.stack(heads), "closed_variances": np.array(variances), "input_head": input_head,
            "input_variance": np.array([max(input_variance, INPUT_VARIANCE_FLOOR)]), "input_bounds": bounds}


def input_range(*row_sets: dict) -> np.ndarray:
    """The input's training range ``(u_lo, u_hi)``: its smallest and largest value on any training step."""
    inputs = np.concatenate([r[1][:, 1] for rows in row_sets for r in rows.values()])
    return np.array([inputs.min(), inputs.max()])


def closed_validation(model: LearnedBankModel, rows: dict) -> float:
    """Log likelihood per step of the held-out closed-loop runs under the closed-loop predictors, every
    hypothesis weighted equally."""
    values = [closed_log_densities(model, np.concatenate([x, np.zeros((len(x), model.w2.shape[0]))], 1), o,
                                   np.full(len(x), h)).mean() for h, (_, _, x, o) in rows.items()]
    return float(np.mean(values))


def train(config: dict, *, seed: int = 0, runs: int = 4000, older: int = 40, hidden: int = 32, features: int = 4,
          iterations: int = 2000, batch: int = 4096, lr: float = 1e-3, predictors: str = "linear",
          progress: bool = True, command: str = "") -> LearnedBankModel:
    if predictors not in PREDICTORS:
        raise ValueError(f"predictors must be one of {PREDICTORS}, got {predictors!r}")
    import torch
    from tqdm import tqdm

    start = time.perf_counter()
    rng = np.random.default_rng(seed)
    n_hyp = 1 + config["max_delay"] * (config["ages"] + 1)
    rows = hypothesis_steps(config, seed, runs, older, rng)
    heads_ls, cov_ls = least_squares(rows, n_hyp)
    closed_rows = hypothesis_steps(config, seed, runs, older, rng, closed=True)
    closed = closed_least_squares(closed_rows, n_hyp, input_range(rows, closed_rows))
    simulated = time.perf_counter() - start
    torch.manual_seed(seed)
    torch.set_num_threads(1)
    gen = torch.Generator().manual_seed(seed)

    def stacked(part: int):
        x = torch.from_numpy(np.concatenate([rows[h][part] for h in range(n_hyp)])).float()
        o = torch.from_numpy(np.concatenate([rows[h][part + 1] for h in range(n_hyp)])).float()
        h = torch.cat([torch.full((len(rows[h][part]),), h) for h in range(n_hyp)])
        return x, o, h

    X, Obs, H = stacked(0)
    Xv, Obsv, Hv = stacked(2)
    weight = (1.0 / torch.bincount(H, minlength=n_hyp).clamp(min=1).float())[H]  # every hypothesis equal
    n_x = X.shape[1]
    mlp = torch.nn.Sequential(torch.nn.Linear(n_x, hidden), torch.nn.Tanh(), torch.nn.Linear(hidden, hidden),
                              torch.nn.Tanh(), torch.nn.Linear(hidden, features))
    from_scratch = predictors == "mlp"
    heads_x = torch.nn.Parameter(torch.from_numpy(heads_ls).float())
    heads_phi = torch.nn.Parameter(torch.zeros(n_hyp, features, 2))
    chol = np.linalg.cholesky(cov_ls)
    log_diag = torch.nn.Parameter(torch.from_numpy(np.log(np.stack([chol[:, 0, 0], chol[:, 1, 1]], 1))).float())
    lower = torch.nn.Parameter(torch.from_numpy(chol[:, 1, 0]).float())

    def log_likelihood(x, o, h):
        z = torch.cat([x, mlp(x)], 1)
        r = o - torch.einsum("bf,bfo->bo", z, torch.cat([heads_x[h], heads_phi[h]], 1))
        l00, l11 = log_diag[h, 0].exp(), log_diag[h, 1].exp()
        e0 = r[:, 0] / l00
        e1 = (r[:, 1] - lower[h] * e0) / l11
        return -0.5 * (e0 ** 2 + e1 ** 2) - log_diag[h].sum(1) - float(np.log(2 * np.pi))

    def validation() -> float:
        """Log likelihood per step of the held-out runs, every hypothesis weighted equally (as in training)."""
        with torch.no_grad():
            ll = torch.cat([log_likelihood(Xv[i:i + 65536], Obsv[i:i + 65536], Hv[i:i + 65536])
                            for i in range(0, len(Xv), 65536)])
            sums = torch.zeros(n_hyp, dtype=torch.float64).index_add_(0, Hv, ll.double())
            return float((sums / torch.bincount(Hv, minlength=n_hyp).clamp(min=1)).mean())

    initial = validation()
    if from_scratch:
        with torch.no_grad():
            heads_x.zero_()
            heads_x.requires_grad_(False)
            heads_phi.copy_(torch.randn(n_hyp, features, 2) / features ** 0.5)
            log_diag.zero_()
            lower.zero_()
    # the least-squares parts move 10 times slower than the MLP and its weights in the heads; from scratch the
    # window's weights stay 0 (not trained) and the rest moves at lr
    groups: list[dict[str, Any]] = ([{"params": [*mlp.parameters(), heads_phi, log_diag, lower]}] if from_scratch
                                    else [{"params": [*mlp.parameters(), heads_phi]},
                                          {"params": [heads_x, log_diag, lower], "lr": lr / 10}])
    opt = torch.optim.Adam(groups, lr=lr)
    sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, iterations)
    bar = tqdm(range(iterations), desc="training", disable=progress_disabled(progress), mininterval=10)
    for _ in bar:
        idx = torch.multinomial(weight, batch, replacement=True, generator=gen)
        loss = -log_likelihood(X[idx], Obs[idx], H[idx]).mean()
        opt.zero_grad()
        loss.backward()
        opt.step()
        sched.step()
    final = validation()
    kept = "trained" if from_scratch or final > initial else "least_squares"
    if kept == "least_squares":  # training did not help on held-out runs: keep the fit it started from
        with torch.no_grad():
            heads_x.copy_(torch.from_numpy(heads_ls).float())
            heads_phi.zero_()
            log_diag.copy_(torch.from_numpy(np.log(np.stack([chol[:, 0, 0], chol[:, 1, 1]], 1))).float())
            lower.copy_(torch.from_numpy(chol[:, 1, 0]).float())
    seconds = time.perf_counter() - start
    print(f"validation log likelihood per step: least squares {initial:.5f}, trained {final:.5f} (kept: {kept}); "
          f"{seconds:.0f} s ({simulated:.0f} s simulation and least squares)", file=sys.stderr)
    linear = [m for m in mlp if isinstance(m, torch.nn.Linear)]
    ld, lo = log_diag.detach().double().numpy(), lower.detach().double().numpy()
    chol = np.zeros((n_hyp, 2, 2))
    chol[:, 0, 0], chol[:, 1, 1], chol[:, 1, 0] = np.exp(ld[:, 0]), np.exp(ld[:, 1]), lo
    cov = chol @ chol.transpose(0, 2, 1)
    family = "realistic" if not config.get("population") else config["population"]
    full_config = {**config, "plant": repr(cruise_control()), "family": family, "command": command,
                   "seed": seed, "data_seeds": seed_groups(config, seed), "closing_step": CLOSING_STEP,
                   "closed_weight": CLOSED_WEIGHT, "input_variance_floor": INPUT_VARIANCE_FLOOR,
                   "runs_per_delay": runs, "older_steps_per_run": older, "hidden": hidden, "features": features,
                   "iterations": iterations, "batch": batch, "lr": lr, "predictors": predictors,
                   "validation_log_likelihood": {"least_squares": initial, "trained": final}, "kept": kept,
                   "training_seconds": seconds}
    heads = torch.cat([heads_x, heads_phi], 1).detach().double().numpy()
    model = LearnedBankModel(
        heads=heads, covariances=cov, w0=linear[0].weight.detach().double().numpy(),
        b0=linear[0].bias.detach().double().numpy(), w1=linear[1].weight.detach().double().numpy(),
        b1=linear[1].bias.detach().double().numpy(), w2=linear[2].weight.detach().double().numpy(),
        b2=linear[2].bias.detach().double().numpy(), config=full_config, **closed)
    model.config["closed_validation_log_likelihood"] = closed_validation(model, closed_rows)
    print(f"closed loop: validation log likelihood per step {model.config['closed_validation_log_likelihood']:.5f}",
          file=sys.stderr)
    return model


def main(argv: Sequence[str] | None = None, *, prog: str | None = None) -> None:
    parser = command_parser(__doc__, prog=prog or "python -m agents.train_learned_bank")
    parser.add_argument("--out", type=Path, required=True, help="model file (.npz)")
    parser.add_argument("--seed", type=non_negative_int, default=0, help="training seed (data and initialisation)")
    parser.add_argument("--runs", type=positive_int, default=4000, help="step-attack runs per delay")
    parser.add_argument("--iterations", type=positive_int, default=2000, help="Adam steps of the likelihood")
    parser.add_argument("--predictors", choices=PREDICTORS, default="linear",
                        help="open-loop predictors: least squares, then the likelihood (linear), or the MLP's "
                             "features read out per hypothesis, from scratch (mlp)")
    parser.add_argument("--hidden", type=positive_int, default=32, help="units per hidden layer of the MLP")
    parser.add_argument("--features", type=positive_int, default=4, help="outputs of the MLP")
    parser.add_argument("--lr", type=positive_float, default=1e-3, help="Adam's learning rate")
    parser.add_argument("--population", choices=("population",),
                        help="draw every training run's loop from this population (its train seeds, "
                             "delay_env.population.TRAIN_SEEDS); default: the nominal realistic loop")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")
    args = parser.parse_args(argv)
    config = {**DEFAULTS, **({"population": args.population} if args.population else {})}
    model = train(config, seed=args.seed, runs=args.runs, hidden=args.hidden, features=args.features,
                  iterations=args.iterations, lr=args.lr, predictors=args.predictors, progress=not args.no_progress,
                  command=provenance("agents.train_learned_bank", argv))
    path = model.save(args.out)
    print(f"saved {path} ({path.stat().st_size // 1024} KB)")


if __name__ == "__main__":
    run_command(main, note="nothing was saved; rerun the command")
