"""Stress test: common-random-numbers stealth (hand cases and the real loop), the attackers, the summary's
verdicts, the CLI's strict JSON and the leaderboard's adaptive-stealth column."""

import json
import subprocess
from pathlib import Path

import numpy as np
import pytest

from agents.policies import ScriptedAttacker
from delay_env import StepDelay
from experiments.board.report import ROW_FIELDS, attach_adaptive, table_cells
from experiments.board.work import probe
from experiments.stress.attackers import GreedyWhiteBox, PiecewiseSchedule
from experiments.stress.report import adaptive_stealth, markdown, plot_summary, summarise
from experiments.stress.setting import Setting
from experiments.stress.stealth import NoAttack, Rollout, episode_scores, evaluate, rollout
from experiments.stress.stealth import summarise as stealth_of
from experiments.stress.tasks import stress_identity

ROOT = Path(__file__).resolve().parents[1]
ROW_KEYS = {"detector", "family", "threshold", "objective", "attacker", "white_box", "stealth", "stealth_se",
            "episodes", "seed"}


def arm(alarm, delay, error=None, closes_at=None):
    delay = np.asarray(delay, dtype=np.int64)
    n = delay.shape[0]
    return Rollout(np.asarray(alarm, dtype=np.int64), delay,
                   np.zeros(delay.shape) if error is None else np.asarray(error, dtype=float),
                   np.full(n, -1, dtype=np.int64) if closes_at is None else np.asarray(closes_at, dtype=np.int64))


def test_a_false_alarm_is_never_a_detection_and_damage_stops_at_the_earlier_alarm():
    s = Setting(objective="delay", max_attack_delay=2, horizon=6)
    delay = [[2, 2, 2, 2, 2, 2]] * 3
    attacked = arm([3, 5, 6], delay)  # alarms at steps 3, 5, none
    clean = arm([6, 2, 6], [[0] * 6] * 3)  # the second episode's noise alarms at step 2 without attack
    scores = episode_scores(attacked, clean, s)
    # 2 steps of delay x 0.1 s per step x 0.1 s: steps before min(tau_a, tau_0)
    np.testing.assert_allclose(scores, np.array([3, 2, 6]) * 0.2 * 0.1)
    result = stealth_of(attacked, clean, s)
    assert result.detection_rate == pytest.approx(1 / 3)  # only the first: the second alarmed after tau_0
    assert result.no_attack_alarm_rate == pytest.approx(1 / 3)
    assert result.ceiling == pytest.approx(np.mean([6, 2, 6]) * 0.2 * 0.1)


def test_damage_is_the_excess_error_after_closing_until_detection():
    s = Setting(objective="damage", horizon=5)
    error_a = [[1.0, 1.0, 5.0, 9.0, 9.0]]
    error_0 = [[1.0, 1.0, 1.0, 1.0, 1.0]]
    attacked = arm([4], [[0, 0, 3, 3, 3]], error_a, closes_at=[2])
    clean = arm([5], [[0] * 5], error_0, closes_at=[2])
    # steps 2 and 3 (closed, before the alarm at 4): (5 - 1) + (9 - 1), times dt
    np.testing.assert_allclose(episode_scores(attacked, clean, s), [12 * 0.1])
    with pytest.raises(ValueError, match="share their seeds"):
        stealth_of(attacked, arm([5], [[0] * 5], error_0, closes_at=[3]), s)


def test_common_random_numbers_on_the_real_loop():
    s = Setting(objective="delay", horizon=300)
    seeds = range(7, 19)
    clean = rollout(NoAttack(), s, "cusum", None, seeds)
    again = rollout(NoAttack(), s, "cusum", None, seeds)
    result, _ = evaluate(NoAttack(), s, "cusum", None, len(seeds), 7, clean=clean)
    assert result.stealth == 0 and result.detection_rate == 0  # no attack, nothing detected
    np.testing.assert_array_equal(clean.alarm, again.alarm)
    # the same episodes in other batches give the same numbers
    halves = [rollout(NoAttack(), s, "cusum", None, part) for part in (range(7, 12), range(12, 19))]
    np.testing.assert_array_equal(np.concatenate([h.alarm for h in halves]), clean.alarm)
    np.testing.assert_array_equal(np.vstack([h.error for h in halves]), clean.error)
    # an attack from step 100 on leaves the first 100 steps of the open loop exactly as without it
    late = rollout(ScriptedAttacker(StepDelay(delay=10, start=100), 300, 20), s, "cusum", None, seeds)
    np.testing.assert_array_equal(late.error[:, :100], clean.error[:, :100])
    assert (late.delay[:, :100] == 0).all() and (late.delay[late.alarm > 100, 100] == 10).all()


def test_damage_objective_closes_the_loop_at_random_steps_unknown_to_the_attacker():
    s = Setting(objective="damage", horizon=1000)
    clean = rollout(NoAttack(), s, "cusum", 1e9, range(20))
    assert ((clean.closes_at >= 100) & (clean.closes_at <= 900)).all() and np.unique(clean.closes_at).size > 10
    result, _ = evaluate(ScriptedAttacker(StepDelay(delay=5, start=0), 1000, 20), s, "cusum", 1e9, 20, 0,
                         clean=clean)
    assert result.stealth > 0 and result.detection_rate == 0  # an unreachable threshold never alarms


def test_greedy_white_box_beats_the_constant_delay_it_starts_from():
    # CUSUM at a tight threshold catches the constant 2 s delay; the greedy attacker keeps below it longer
    s = Setting(objective="delay", horizon=400)
    seeds = range(3, 43)
    clean = rollout(NoAttack(), s, "cusum", 8.0, seeds)
    constant = rollout(ScriptedAttacker(StepDelay(delay=20, start=0), 400, 20), s, "cusum", 8.0, seeds)
    greedy = rollout(GreedyWhiteBox(20), s, "cusum", 8.0, seeds)
    assert (constant.alarm < clean.alarm).mean() > 0.5
    gain = episode_scores(greedy, clean, s) - episode_scores(constant, clean, s)  # paired: same noise
    assert gain.mean() > 2 * gain.std(ddof=1) / np.sqrt(gain.size)


def test_piecewise_schedule_moves_one_step_at_its_rate_towards_each_level():
    s = Setting(max_attack_delay=10, horizon=200)  # segments of 40 steps
    policy = PiecewiseSchedule.decode([0.5, 0.5, 0.0, 0.0, 1.0, 2 / 49], s)  # levels 5 5 0 0 10, every 3 steps
    assert policy.levels.tolist() == [5, 5, 0, 0, 10] and policy.every == 3
    delays = rollout(policy, s, "cusum", 1e9, [0]).delay[0]
    assert (np.abs(np.diff(delays)) <= 1).all() and delays[:4].tolist() == [1, 1, 1, 2]
    assert delays[40] == 5 and delays[110] == 0 and delays[-1] == 10 and delays[:160].max() == 5


def row(attacker, kind, stealth, se, selection=None, **extra):
    return {"detector": "d", "family": "realistic", "objective": "delay", "max_attack_delay": 20,
            "threshold": 1.0, "attacker": attacker, "kind": kind, "white_box": kind == "white-box greedy",
            "stealth": stealth, "stealth_se": se, "selection_stealth": stealth if selection is None else selection,
            "seed": 0, "ceiling": 200.0, "no_attack_alarm_rate": 0.01, "no_attack_alarm_low": 0.005,
            "no_attack_alarm_high": 0.02, **extra}


def test_summary_verdicts():
    beats = summarise([row("constant", "scripted", 100, 2), row("greedy", "white-box greedy", 120, 3)], 0.01)[0]
    assert beats["strongest"] == "greedy" and beats["margin"] == 20 and beats["verdict"].startswith("beats")
    close = summarise([row("constant", "scripted", 100, 5), row("ppo", "ppo", 104, 5)], 0.01)[0]
    assert close["verdict"].startswith("does not beat")
    ceiling = summarise([row("constant", "scripted", 198, 1.5), row("ppo", "ppo", 199, 1)], 0.01)[0]
    assert "ceiling" in ceiling["verdict"]
    # on the same episodes (common random numbers) the margin's error is that of the paired differences
    base = np.linspace(0, 200, 50)
    paired = summarise([row("constant", "scripted", base.mean(), base.std(ddof=1) / np.sqrt(50), scores=base),
                        row("ppo", "ppo", base.mean() + 1, base.std(ddof=1) / np.sqrt(50), scores=base + 1)], 0.01)[0]
    assert paired["margin"] == pytest.approx(1) and paired["margin_se"] == 0
    assert paired["verdict"].startswith("beats")  # independent errors (8.3 each) would call 1 a tie
    # the strongest is chosen on the selection episodes, not on the reported ones
    chosen = summarise([row("a", "scripted", 100, 1, selection=90), row("b", "ppo", 95, 1, selection=99)], 0.01)[0]
    assert chosen["strongest"] == "b" and chosen["margin"] == -5


def test_a_detector_whose_held_out_false_alarms_exceed_the_budget_is_flagged(tmp_path):
    at = summarise([row("constant", "scripted", 100, 2)], 0.01)[0]
    off = summarise([row("constant", "scripted", 10, 2, no_attack_alarm_rate=0.15, no_attack_alarm_low=0.11,
                         no_attack_alarm_high=0.19)], 0.01)[0]
    assert not at["above_budget"] and off["above_budget"]
    meta = {"family": "realistic", "fa_budget": 0.01, "command": "c"}
    page = markdown([at, {**off, "detector": "e"}], [], meta)
    assert "**0.150 [0.110, 0.190] above the budget**" in page and page.count("above the budget") == 1
    if plot_summary([at, {**off, "detector": "e"}], tmp_path / "summary.png", "t") is not None:
        assert (tmp_path / "summary.png").stat().st_size > 0
    from experiments.board.report import attach_adaptive

    rows = [{"detector": name, "family": "realistic", "plant": "car", "detector_kwargs": "{}", "status": "ok",
             "variant": "calibrated"} for name in ("d", "e")]
    attach_adaptive(rows, {("d", "realistic"): at, ("e", "realistic"): {**off, "detector": "e"}})
    assert rows[0]["adaptive_attacker"] == "constant"
    assert rows[1]["adaptive_attacker"] == "constant; 15.0 % false alarms without attack, above the budget"


def test_leaderboard_merges_fresh_results_only(tmp_path):
    summary = summarise([row("constant", "scripted", 100, 2), row("greedy", "white-box greedy", 120, 3)], 0.01)
    meta = {"family": "realistic", "fa_budget": 0.01, "quick": False, "versions": {"d": stress_identity("d")},
            "command": "c"}
    fresh, stale, quick = tmp_path / "fresh.json", tmp_path / "stale.json", tmp_path / "quick.json"
    fresh.write_text(json.dumps({"meta": meta, "summary": summary}))
    bumped = {**stress_identity("d"), "stress": -1}
    stale.write_text(json.dumps({"meta": {**meta, "versions": {"d": bumped}}, "summary": summary}))
    quick.write_text(json.dumps({"meta": {**meta, "quick": True}, "summary": summary}))
    found, notes = adaptive_stealth([tmp_path / "missing.json", stale, quick, fresh], {"realistic": 0.01})
    assert set(found) == {("d", "realistic")} and found[("d", "realistic")]["strongest"] == "greedy"
    assert any("stale" in n for n in notes) and any("--quick" in n for n in notes)
    assert adaptive_stealth([fresh], {"realistic": 0.05})[0] == {}  # another budget is another operating point
    # a detector edited since the run is dropped (and named), the others' results stay
    other = [{**s, "detector": "e"} for s in summary]
    mixed = tmp_path / "mixed.json"
    identity = stress_identity("e")
    versions = {"d": stress_identity("d"), "e": {**identity, "stress": {**identity["stress"], "damage": -1}}}
    mixed.write_text(json.dumps({"meta": {**meta, "versions": versions},
                                 "summary": summary + other}))
    partly, notes = adaptive_stealth([mixed], {"realistic": 0.01})
    assert set(partly) == {("d", "realistic")} and any("e stale (stress.damage -1 -> 2)" in n for n in notes)
    malformed = tmp_path / "malformed.json"
    malformed.write_text(json.dumps({"meta": meta, "summary": [{"stealth": 1.0}]}))  # a row without its detector
    nothing, notes = adaptive_stealth([malformed], {"realistic": 0.01})
    assert nothing == {} and any("unreadable (KeyError" in n for n in notes)
    board = [{name: None for name in ROW_FIELDS} | {"detector": "d", "detector_kwargs": "{}", "family": "realistic",
              "variant": v, "status": "ok", "scenario": "table1"} for v in ("calibrated", "default")]
    attach_adaptive(board, found)
    assert board[0]["adaptive_stealth_s2"] == 120 and board[0]["adaptive_attacker"] == "greedy"
    assert board[1]["adaptive_stealth_s2"] is None  # a raw default threshold is not the stress test's
    assert "120.0 +- 3.0 (greedy)" in table_cells(board[0])


def _refuse(constant: str):
    raise ValueError(f"not strict JSON: {constant}")


@pytest.mark.slow
def test_quick_command_writes_strict_json_and_resumes(tmp_path):
    from tests.test_readme import readme_command

    command = readme_command("experiments.stress_test --quick")  # the README's quickstart, in a temporary folder
    command[command.index("--out") + 1] = str(tmp_path)
    command.append("--no-progress")
    # a hang guard, not a speed target: 71 s on a fast day, 357 s on 2026-12-22's slow 2-core machine
    done = subprocess.run(command, cwd=ROOT, capture_output=True, text=True, timeout=900)
    assert done.returncode == 0, done.stderr[-3000:]
    data = json.loads((tmp_path / "stress_test.json").read_text(), parse_constant=_refuse)
    rows = data["rows"]
    assert rows and all(ROW_KEYS <= set(r) for r in rows)
    assert {r["detector"] for r in rows} == {"imm", "cusum"} and {r["objective"] for r in rows} == {"delay", "damage"}
    assert {r["kind"] for r in rows} == {"scripted", "white-box greedy", "cma-es", "ppo", "recurrent-ppo",
                                         "ppo-whitebox"}
    assert all(r["white_box"] == (r["kind"] in ("white-box greedy", "ppo-whitebox")) for r in rows)
    for r in rows:  # the operating point is the calibrated one (raw defaults a labelled extra), with its held-out rate
        c = data["meta"]["calibration"][r["detector"]][r["objective"]]
        assert r["threshold"] == c["threshold" if r["operating_point"] == "calibrated" else "default_threshold"]
        assert 0 <= r["no_attack_alarm_rate"] <= r["no_attack_alarm_high"] <= 1
    assert {r["operating_point"] for r in rows} == {"calibrated", "default"}
    assert {r["kind"] for r in rows if r["operating_point"] == "default"} == {"scripted", "white-box greedy"}
    assert {(s["detector"], s["objective"], s["max_attack_delay"]) for s in data["summary"]} == {
        (d, o, m) for d in ("imm", "cusum") for o in ("delay", "damage") for m in (10, 20)}
    assert "command: python -m experiments.stress_test --quick" in done.stdout
    again = subprocess.run(command, cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert again.returncode == 0
    assert json.loads((tmp_path / "stress_test.json").read_text())["rows"] == rows  # served from the cache
    with pytest.raises(ValueError, match="not strict JSON"):  # the strictness check itself can fail
        json.loads('{"x": NaN}', parse_constant=_refuse)


def test_white_box_margin_is_negative_below_the_alarm_and_zero_at_it():
    from experiments.stress.learned import statistic_margin

    high = statistic_margin(np.array([0.0, 5.0, 23.0, 40.0]), 23.0, alarm_on_low=False)  # CUSUM-like
    low = statistic_margin(np.array([0.9, 1e-3, 4e-7, 1e-9]), 4e-7, alarm_on_low=True)  # IMM-like
    for margin in (high, low):
        assert (np.diff(margin) > 0).all() and margin[2] == pytest.approx(0) and margin[1] < 0 < margin[3]


def test_repeated_policy_holds_each_decision():
    from experiments.stress.learned import Repeated

    class Counter:
        calls = 0

        def predict(self, observation, state=None, episode_start=None, deterministic=True):
            self.calls += 1
            return np.full(2, self.calls), state

    policy = Repeated(Counter(), 3)
    obs = np.zeros((2, 5), dtype=np.float32)
    actions = [policy.predict(obs, episode_start=np.array([k == 0] * 2))[0][0] for k in range(7)]
    assert actions == [1, 1, 1, 2, 2, 2, 3]
    assert policy.predict(obs, episode_start=np.ones(2, dtype=bool))[0][0] == 4  # a new batch decides at once


def test_each_objective_is_calibrated_on_its_own_loop():
    from experiments.stress.setting import CLOSING, HORIZON
    from experiments.stress.tasks import CALIBRATION_SEED, calibration_setting_scenario

    delay = calibration_setting_scenario("realistic")
    assert delay.closed_loop_from is None and not delay.attacked and delay.n_steps >= HORIZON
    # damage: the setting's own no-attack episodes, closing at random steps like the attacked ones
    env = Setting("population", "damage").make_env(None, None, 64)
    closes_at = env.reset(seed=list(range(CALIBRATION_SEED, CALIBRATION_SEED + 64)))[1]["closes_at"]
    assert CLOSING[0] <= closes_at.min() < closes_at.max() <= CLOSING[1] and np.unique(closes_at).size > 32


@pytest.mark.parametrize(("detector", "never"), [("cusum", 1e9), ("imm", 1e-300)])
def test_clean_maxima_are_the_environment_s_own_statistic(detector, never):
    """The damage calibration's scores equal the statistic the episodes' detector computes (at a threshold
    it never reaches), for a detector alarming high and one alarming low."""
    from experiments.stress.stealth import clean_maxima

    setting, seeds = Setting("population", "damage", horizon=200), list(range(40, 48))
    low = probe((detector, "{}"))["alarm_on_low"]
    maxima = clean_maxima(setting, detector, seeds, alarm_on_low=low)
    env = setting.make_env(detector, never, len(seeds))
    env.reset(seed=seeds)
    best = np.full(len(seeds), -np.inf)
    for _ in range(setting.horizon):
        _, _, terminated, _, info = env.step(np.zeros(len(seeds), dtype=np.int64))
        assert not terminated.any()
        best = np.maximum(best, -info["statistic"] if low else info["statistic"])
    assert np.array_equal(maxima, best) and np.unique(maxima).size == len(seeds)


def test_learned_attacker_training_is_deterministic_for_a_seed():
    """Same seed, same curve and parameters (twice in one process); another seed differs (not vacuous)."""
    import torch

    from experiments.stress.learned import train_attacker
    from experiments.stress.retrain import first_difference

    def trained(seed):
        policies, curve, _ = train_attacker("ppo", Setting(horizon=200), "cusum", 8.0, True, timesteps=4096,
                                            seed=seed, snapshots=1)
        return curve, torch.nn.utils.parameters_to_vector(policies[-1][1].parameters()).detach()

    (curve, params), (again, params_again), (other, params_other) = trained(0), trained(0), trained(1)
    assert len(curve) == 2 and first_difference(again, curve) is None
    assert torch.equal(params, params_again)
    assert not torch.equal(params, params_other) and first_difference(other, curve) == 0


def test_first_difference_of_training_curves():
    from experiments.stress.retrain import first_difference

    a = [{"steps": 1, "mean_return": 1.0}, {"steps": 2, "mean_return": 2.0}]
    assert first_difference(a, list(a)) is None
    assert first_difference(a, [a[0], {"steps": 2, "mean_return": 2.5}]) == 1
    assert first_difference(a, a[:1]) == 1


def test_retrain_names_a_missing_row_or_report(capsys):
    from experiments.stress.retrain import main

    for argv in (["nope", "delay", "ppo", "0"], ["cusum", "delay", "ppo", "0", "--json", "/no/such.json"]):
        with pytest.raises(SystemExit):
            main(argv)
        assert "argument --json" in capsys.readouterr().err


def test_detector_is_repeated_as_on_the_board_and_the_old_spelling_still_works(capsys):
    from experiments.stress_test import parse_args

    new = parse_args(["--detector", "imm", "--detector", "cusum"])
    assert capsys.readouterr().err == ""
    old = parse_args(["--detectors", "imm", "cusum"])
    assert new.detectors == old.detectors == ["imm", "cusum"]
    assert "--detectors A B is deprecated; use --detector A --detector B" in capsys.readouterr().err
    assert parse_args(["--max-delay", "15"]).max_delay == 15
    assert capsys.readouterr().err == ""
    assert parse_args(["--max-attack-delay", "15"]).max_delay == 15
    assert "--max-attack-delay is deprecated; use --max-delay" in capsys.readouterr().err


def test_the_stress_test_attacks_the_board_s_default_detectors_on_the_ranking_family():
    from detectors.registry import DEFAULT
    from experiments.leaderboard import RANKING_FAMILY
    from experiments.stress_test import parse_args

    args = parse_args([])
    assert args.family == RANKING_FAMILY
    assert args.detectors == [d for d in DEFAULT if not d.startswith("sentinel")]


def test_a_population_stress_setting_is_keyed_by_its_population_s_version():
    from experiments.board.suite import FAMILY_VERSIONS

    assert Setting(family="population").family == "population"
    with pytest.raises(ValueError, match="family must be one of"):
        Setting(family="lab")
    nominal, drawn = stress_identity("cusum"), stress_identity("cusum", "population")
    assert drawn["families"] == {**nominal["families"], "population": FAMILY_VERSIONS["population"]}
    assert {k: v for k, v in drawn.items() if k != "families"} == {k: v for k, v in nominal.items() if k != "families"}
    assert stress_identity("cusum", "paper") == nominal  # the loop families' keys are unchanged


def test_publish_attaches_a_finished_stress_test_without_rerunning_the_board(tmp_path):
    from experiments.board.publish import reattach_stress

    summary = summarise([row("constant", "scripted", 100, 2), row("greedy", "white-box greedy", 120, 3)], 0.01)
    meta = {"family": "realistic", "fa_budget": 0.01, "quick": False, "versions": {"d": stress_identity("d")},
            "command": "c"}
    stress = tmp_path / "stress.json"
    stress.write_text(json.dumps({"meta": meta, "summary": summary}))
    cell = {name: None for name in ROW_FIELDS} | {"detector_kwargs": "{}", "family": "realistic", "plant": "car",
                                                   "variant": "calibrated", "status": "ok", "scenario": "table1",
                                                   "add_s": 1.0, "add_se_s": 0.1, "runs": 10}
    rows = [cell | {"detector": "d"}, cell | {"detector": "e", "adaptive_stealth_s2": 5.0,
                                               "adaptive_stealth_se_s2": 1.0, "adaptive_attacker": "old"}]
    board_meta = {"fa_budget": 0.01, "families": ["realistic"], "runs": 10, "calibration_runs": 10,
                  "command": "board", "curves": {}, "suite_version": 4, "seconds": 1.0,
                  "descriptions": {}, "failed": [], "succeeded": 2}
    board = tmp_path / "board"
    board.mkdir()
    (board / "leaderboard.json").write_text(json.dumps({"meta": board_meta, "rows": rows}))
    notes = reattach_stress(board, [stress])
    published = json.loads((board / "leaderboard.json").read_text())
    d, e = published["rows"]
    assert (d["adaptive_stealth_s2"], d["adaptive_attacker"]) == (120, "greedy")
    assert e["adaptive_stealth_s2"] is None  # the stress test no longer covers it: cleared, not kept stale
    assert published["meta"]["stress_test"] == notes and any(str(stress) in n for n in notes)
    assert "120.0 +- 3.0 (greedy)" in (board / "leaderboard.md").read_text()
