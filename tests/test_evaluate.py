"""evaluate.py end to end: --quick outputs, export round trip, policy.json against the env, bad input."""
import contextlib
import io
import json
import os
import subprocess
import sys

import numpy as np
import pytest
import torch

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, ROOT)
import checkpoint  # noqa: E402
import dynawm  # noqa: E402
import config as C  # noqa: E402
import env as E  # noqa: E402
import evaluate as ev  # noqa: E402
import export  # noqa: E402
import hop_check  # noqa: E402
import metrics  # noqa: E402
import report  # noqa: E402
import train  # noqa: E402

RESULT_KEYS = {"format_version", "checkpoint", "variant", "method", "method_label", "paper_key", "iteration",
               "policy", "robot", "protocol", "success", "table5", "flat", "representation", "recovery", "wall_time_s"}
CELL_KEYS = {"success", "success_per_run", "fell", "stalled", "left_lane", "e_smooth", "e_acc", "e_engy",
             "time_to_goal_s", "robots_per_run", "failures_risers_passed"}


def _run(args):
    """train.py's or evaluate.py's main(args[1:]) in this process, its stdout, stderr and exit status as a subprocess
    would give them (a subprocess costs ~8 s of imports; the command line itself is tested in test_cli_errors.py)."""
    main = {"train.py": train.main, "evaluate.py": ev.main}[args[0]]
    out, err = io.StringIO(), io.StringIO()
    torch.set_num_threads(1)       # on a busy 2-core machine torch's thread pool makes tiny networks 4x slower
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        try:
            code = main(list(args[1:]))
        except SystemExit as e:    # argparse's own errors
            code = e.code
    return subprocess.CompletedProcess(args, code, out.getvalue(), err.getvalue())


@pytest.fixture(scope="module")
def trained_ckpt(tmp_path_factory):
    """A checkpoint from a real 2-iteration training run with tiny settings."""
    run_dir = tmp_path_factory.mktemp("train")
    r = _run(["train.py", "--iterations", "2", "--num-envs", "16", "--seed", "0", "--device", "cpu",
              "--run-dir", str(run_dir), "--set", "algorithm.num_steps=8", "--no-progress"])
    assert r.returncode == 0, r.stderr[-2000:]
    path = os.path.join(run_dir, "checkpoints", "last.pt")
    assert os.path.isfile(path), f"train.py wrote no checkpoints/last.pt under {run_dir}"
    return path


@pytest.fixture(scope="module")
def quick_out(trained_ckpt, tmp_path_factory):
    out = tmp_path_factory.mktemp("eval")
    r = _run(["evaluate.py", trained_ckpt, "--quick", "--save-latents", "--out", str(out)])
    assert r.returncode == 0, r.stderr[-2000:]
    return out


def test_quick_writes_every_output_with_documented_keys(quick_out):
    names = {"results.json", "tables.md", "success_vs_riser.png", "motion_vs_riser.png", "singular_spectrum.png",
             "pca_teacher.png", "pca_student.png", "latents.npz"}
    assert names <= set(os.listdir(quick_out))
    for n in names:
        assert os.path.getsize(quick_out / n) > 100, n
    res = json.loads((quick_out / "results.json").read_text())
    assert RESULT_KEYS <= set(res)
    assert res["variant"] == "dynawm-res-mt" and res["policy"] == "student" and res["paper_key"] == "ours"
    grid = res["success"]["grid"]
    assert sorted((c["tread"], c["riser"]) for c in grid) == [(0.32, h) for h in (0.12, 0.16, 0.18, 0.20)]  # quick
    for cell in grid + list(res["success"]["by_riser"].values()) + list(res["table5"].values()):
        assert CELL_KEYS <= set(cell)
        total = sum(cell[k]["mean"] for k in ("success", "fell", "stalled", "left_lane"))
        assert total == pytest.approx(100.0)  # every robot gets exactly one outcome
        hist = cell["failures_risers_passed"]["histogram"]     # one entry per failure (a single run here)
        assert sum(hist) == round(cell["robots_per_run"] * (100 - cell["success"]["mean"]) / 100)
    assert set(res["table5"]) == {"irregular_16cm", "flight_20cm"}
    rep = res["representation"]
    assert rep["num_robots_per_run"] == [11]                     # 16 robots over 11 probe lanes: one each
    for enc in ("teacher", "student"):
        for target in ("height", "friction"):
            assert set(rep[enc][target]) == {"pc_corr", "linear_probe"}
            assert rep[enc][target]["pc_corr"]["mean"] is not None
            assert rep[enc][target]["linear_probe"]["mean"] is None     # a fit on 11 robots: below the floor
        assert rep[enc]["effective_rank"]["mean"] is not None
        assert len(rep[enc]["singular_values_mean"]) == 32
    assert set(rep["cca"]) == {"first", "mean"}
    flat = res["flat"]
    assert set(flat) == {"tracking_lin_vel", "tracking_ang_vel", "fell"}
    assert 0.0 <= flat["tracking_lin_vel"]["mean"] <= 1.0 and 0.0 <= flat["fell"]["mean"] <= 100.0
    assert rep["cca"]["first"]["mean"] is None and rep["cca"]["mean"]["mean"] is None
    assert res["protocol"]["runs"] == 1 and res["protocol"]["quick"] and res["protocol"]["agents_per_lane"] == 16

    lat = np.load(quick_out / "latents.npz")
    assert set(lat.files) == {"teacher", "student", "height", "friction", "run", "agent", "step"}
    n = lat["height"].shape[0]
    assert n == sum(rep["num_samples_per_run"]) > 0
    assert lat["teacher"].shape == lat["student"].shape == (n, 32)
    risers = np.array(report.PROTOCOL["probe"]["risers_m"])
    assert np.abs(lat["height"][:, None] - risers[None]).min(axis=1).max() < 1e-6  # labels = lane risers
    lo, hi = res["protocol"]["training_friction_range"]
    assert np.all((lat["friction"] >= lo - 1e-6) & (lat["friction"] <= hi + 1e-6))
    assert np.ptp(lat["friction"]) > 0  # friction really is drawn in the probe

    md = (quick_out / "tables.md").read_text()
    assert "## Table I" in md and "## Table II" in md and "## Table V" in md
    assert md.count("| Ours [quick, n = 16] | ") >= 1 + 4  # 1 Table II row (32 cm) + 4 motion rows
    assert "quick (n = 16 robots per cell, 1 run)" in md and "| Ours | " not in md
    assert "98.0 ± 1.4" in md  # the paper's reference column


def test_compare_from_results_json(quick_out, tmp_path):
    res = str(quick_out / "results.json")
    r = _run(["evaluate.py", "--compare", res, res, "--out", str(tmp_path)])
    assert r.returncode == 0, r.stderr
    md = (tmp_path / "tables.md").read_text()
    # one row per checkpoint; the same checkpoint twice is told apart by its place in the list
    rows = [line for line in md.splitlines() if "| 32 cm |" in line]           # quick: the 32 cm treads
    assert len(rows) == 2 and rows[0].startswith("| Ours [0: ") and rows[1].startswith("| Ours [1: ")
    assert len(json.loads((tmp_path / "results.json").read_text())["methods"]) == 2


def test_probe_only_gives_the_full_runs_table1_and_mixes_in_compare(trained_ckpt, quick_out, tmp_path):
    out = tmp_path / "probe"
    r = _run(["evaluate.py", trained_ckpt, "--quick", "--probe-only", "--out", str(out)])
    assert r.returncode == 0, r.stderr[-2000:]
    assert "success_vs_riser.png" not in os.listdir(out) and "pca_teacher.png" in os.listdir(out)
    res = json.loads((out / "results.json").read_text())
    assert not {"success", "table5", "flat"} & set(res) and res["protocol"]["probe_only"]
    full = json.loads((quick_out / "results.json").read_text())
    # the probe draws its own seed, so skipping the other sections leaves its samples unchanged
    assert res["representation"] == full["representation"]
    md = (out / "tables.md").read_text()
    assert "## Table I" in md and "## Table II" not in md

    r = _run(["evaluate.py", "--compare", str(out / "results.json"), str(quick_out / "results.json"),
              "--out", str(tmp_path / "cmp")])
    assert r.returncode == 0, r.stderr
    md = (tmp_path / "cmp" / "tables.md").read_text()
    assert md.count("| Height | Tea. (Ours [") == 2  # Table I: both
    rows = [line for line in md.splitlines() if "| 32 cm |" in line]
    assert len(rows) == 1 and rows[0].startswith("| Ours [1: ")  # Table II: the full result only


def test_flat_only_gives_the_full_runs_flat_section_and_mixes_in_compare(trained_ckpt, quick_out, tmp_path):
    out = tmp_path / "flat"
    r = _run(["evaluate.py", trained_ckpt, "--quick", "--flat-only", "--out", str(out)])
    assert r.returncode == 0, r.stderr[-2000:]
    assert set(os.listdir(out)) == {"results.json", "tables.md"}     # no probe: no PCA, no spectrum
    res = json.loads((out / "results.json").read_text())
    assert not {"success", "table5", "representation"} & set(res) and res["protocol"]["flat_only"]
    full = json.loads((quick_out / "results.json").read_text())
    # the flat-ground test draws its own seed, so run alone it gives the full evaluation's numbers
    assert res["flat"] == full["flat"]
    md = (out / "tables.md").read_text()
    assert "## Flat-ground tracking" in md and "## Table II" not in md and "| Height |" not in md
    assert f"| Ours [quick, n = 16] | {full['flat']['tracking_lin_vel']['mean']:.3f} |" in md

    r = _run(["evaluate.py", "--compare", str(out / "results.json"), str(quick_out / "results.json"),
              "--out", str(tmp_path / "cmp")])
    assert r.returncode == 0, r.stderr
    md = (tmp_path / "cmp" / "tables.md").read_text()
    assert md.count("| Height | Tea. (Ours [") == 1                  # Table I: the full result only
    flat_rows = md.split("## Flat-ground tracking")[1].split("##")[0]
    assert flat_rows.count("| Ours [") == 2                           # flat ground: both

    for extra, msg in ((["--probe-only"], "exclude each other"), (["--risers", "0.04"], "--flat-only does not run"),
                       (["--save-latents"], "--flat-only does not run")):
        r = _run(["evaluate.py", trained_ckpt, "--quick", "--flat-only", *extra, "--out", str(tmp_path / "o")])
        assert r.returncode == 2 and msg in r.stderr and "Traceback" not in r.stderr, (extra, r.stderr)


def test_recovery_only_gives_the_full_runs_stand_up_section(trained_ckpt, quick_out, tmp_path):
    out = tmp_path / "rec"
    r = _run(["evaluate.py", trained_ckpt, "--quick", "--recovery-only", "--out", str(out)])
    assert r.returncode == 0, r.stderr[-2000:]
    assert set(os.listdir(out)) == {"results.json", "tables.md"}
    res = json.loads((out / "results.json").read_text())
    assert not {"success", "table5", "flat", "representation"} & set(res) and res["protocol"]["recovery_only"]
    assert list(res["recovery"]) == ["front", "back", "left", "right"]
    assert all(c["robots_per_run"] == 16 and 0.0 <= c["success"]["mean"] <= 100.0 for c in res["recovery"].values())
    full = json.loads((quick_out / "results.json").read_text())
    assert res["recovery"] == full["recovery"]        # its own seeds: alone it gives the full evaluation's numbers
    md = (out / "tables.md").read_text()
    assert "## Standing up from a fall" in md and md.count("| Ours [quick, n = 16] | ") == 4
    r = _run(["evaluate.py", trained_ckpt, "--quick", "--recovery-only", "--flat-only", "--out", str(tmp_path / "o")])
    assert r.returncode == 2 and "exclude each other" in r.stderr and "Traceback" not in r.stderr


def test_recovery_rule_on_scripted_robots():
    """Two robots start lying on their backs: robot 0 is left lying, robot 1 is placed upright at its home pose and
    held there; only robot 1 stands up, 1 s after it was placed (the trial's first step)."""
    import recovery
    cfg = C.load_config(None)
    c = recovery.recovery_env_cfg(cfg["env"], "back")
    env = E.WheelLeggedEnv(c, 2, seed=0)
    env.reset()
    det = metrics.RecoveryDetector(2, hold_steps=50, limit_steps=recovery.recovery_steps(env.dt))
    home = env.qpos_home.copy()
    home[:2] = env.base_pos[1, :2]
    while not det.finished:
        env._qpos[1], env._qvel[1] = home, 0.0          # held upright
        env.batch.forward(ids=[1])
        _, _, done, _ = env.step(np.zeros((2, 8), np.float32))
        det.update(env.is_upright(), done)
    assert det.success.tolist() == [False, True] and det.upright_from[1] == 0 and det.steps == 250
    # a robot upright for 0.98 s when the 5 s run out has failed; one whose episode ends first has too
    d = metrics.RecoveryDetector(2, hold_steps=50, limit_steps=250)
    for t in range(250):
        d.update([t >= 201, t < 40], [False, t == 39])
    assert d.success.tolist() == [False, False] and d.finished


def _rollout_histories(ckpt_path, steps=40):
    cfg, agent, ckpt = checkpoint.load_checkpoint(ckpt_path)
    c = ev.scene_env_cfg(cfg["env"], [report._lane(0.32, 0.16, 10)], 0.5, 30.0)
    env = ev.make_env(c, 4, 0, ckpt)
    act = ev.make_actor(agent, "student")
    obs = env.reset()
    hist = []
    for _ in range(steps):
        obs, _, _, _ = env.step(act(obs))
        hist.append(obs["obs_history"])
    return agent, np.concatenate(hist)


def test_a_temporal_student_at_h50_exports_and_runs_from_its_files(tmp_path):
    """policy.student_encoder_type tcn with a 50-step history: the exported policy.pt, in a fresh process, gives the
    checkpoint's deployed actions on (B, 50, 30) histories, and policy.json says H = 50."""
    run_dir = tmp_path / "tcn"
    r = _run(["train.py", "--schedule", "paper", "--iterations", "1", "--num-envs", "8", "--no-progress",
              "--run-dir", str(run_dir), "--set", "algorithm.num_steps=4", "--set", "env.terrain.mode=flat",
              "--set", "policy.student_encoder_type=tcn", "--set", "env.observation.history_len=50"])
    assert r.returncode == 0, r.stderr[-2000:]
    ckpt_path = str(run_dir / "checkpoints" / "last.pt")
    r = _run(["evaluate.py", ckpt_path, "--export", str(tmp_path / "out")])
    assert r.returncode == 0 and "input (B, 50, 30)" in r.stderr, r.stderr[-2000:]
    spec = json.loads((tmp_path / "out" / "policy.json").read_text())
    assert spec["input"]["shape"] == [-1, 50, 30] and spec["input"]["history_len"] == 50
    _, agent, _ = checkpoint.load_checkpoint(ckpt_path)
    inputs = np.random.default_rng(1).normal(size=(6, 50, 30)).astype(np.float32)
    with torch.no_grad():
        expected = agent.act_student(torch.from_numpy(inputs), torch.from_numpy(inputs[:, -1])).numpy()
    np.save(tmp_path / "inputs.npy", inputs)
    code = ("import sys, numpy as np, torch; d = sys.argv[1]; m = torch.jit.load(d + '/out/policy.pt'); "
            "np.save(d + '/got.npy', m(torch.from_numpy(np.load(d + '/inputs.npy'))).detach().numpy())")
    r = subprocess.run([sys.executable, "-c", code, str(tmp_path)], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    np.testing.assert_allclose(np.load(tmp_path / "got.npy"), expected, rtol=1e-5, atol=1e-5)


def test_export_round_trip_in_fresh_process(trained_ckpt, tmp_path):
    r = _run(["evaluate.py", trained_ckpt, "--export", str(tmp_path)])
    assert r.returncode == 0, r.stderr
    agent, hist = _rollout_histories(trained_ckpt)
    rng = np.random.default_rng(0)
    inputs = np.concatenate([hist, rng.normal(size=(16,) + hist.shape[1:]).astype(np.float32)])
    with torch.no_grad():
        expected = agent.act_student(torch.from_numpy(inputs), torch.from_numpy(inputs[:, -1])).numpy()
    np.save(tmp_path / "inputs.npy", inputs)
    code = ("import sys, numpy as np, torch; d = sys.argv[1]; "
            "m = torch.jit.load(d + '/policy.pt'); "
            "np.save(d + '/out.npy', m(torch.from_numpy(np.load(d + '/inputs.npy'))).detach().numpy())")
    r = subprocess.run([sys.executable, "-c", code, str(tmp_path)], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    got = np.load(tmp_path / "out.npy")
    assert got.shape == expected.shape == (inputs.shape[0], 8)
    np.testing.assert_allclose(got, expected, rtol=1e-5, atol=1e-5)
    assert np.abs(expected).max() > 0  # a real action, not zeros
    spec = json.loads((tmp_path / "policy.json").read_text())
    assert spec["input"]["shape"][1:] == list(inputs.shape[1:])


def test_policy_json_rebuilds_the_env_observation(trained_ckpt, tmp_path):
    cfg, agent, ckpt = checkpoint.load_checkpoint(trained_ckpt)
    c = ev.scene_env_cfg(cfg["env"], [report._lane(0.32, 0.16, 10)], 0.5, 30.0)
    env = ev.make_env(c, 3, 1, ckpt)
    spec = export.policy_spec(cfg, ckpt, env, export.trained_model_xml(cfg["env"]))
    env.reset()
    rng = np.random.default_rng(1)
    for _ in range(10):
        obs, _, _, _ = env.step(rng.uniform(-1, 1, (3, 8)).astype(np.float32))
    names = spec["joint_names"]
    raw = {"ang_vel": env.base_ang_vel, "projected_gravity": env.projected_gravity, "commands": env.commands,
           "joint_vel": env.joint_vel, "last_actions": env.actions}
    rebuilt = np.zeros_like(obs["obs"])
    for p in spec["observation"]["pieces"]:
        if p["name"] == "leg_joint_pos":
            value = env.joint_pos[:, [names.index(j) for j in p["joints"]]] - np.array(p["subtract"])
        else:
            value = raw[p["name"]]
        rebuilt[:, p["offset"]:p["offset"] + p["size"]] = np.array(p["scale"]) * value
    np.testing.assert_allclose(rebuilt, obs["obs"], rtol=1e-5, atol=1e-5)
    np.testing.assert_array_equal(obs["obs_history"][:, -1], obs["obs"])  # newest row last, as documented
    assert spec["rates"]["control_hz"] == pytest.approx(50.0)
    assert spec["torque_limit"]["wheel_L"] == cfg["env"]["control"]["torque_limit_wheel"]


def _one_line_error(r, needle):
    assert r.returncode != 0
    assert "Traceback" not in r.stderr, r.stderr
    lines = [ln for ln in r.stderr.splitlines() if ln.strip()]
    assert len(lines) == 1 and needle in lines[0], r.stderr


def test_bad_input_fails_with_one_line(trained_ckpt, tmp_path):
    junk = tmp_path / "junk.pt"
    junk.write_bytes(b"not a checkpoint")
    _one_line_error(_run(["evaluate.py", str(junk), "--quick", "--out", str(tmp_path / "o")]), "not a DynaWM checkpoint")

    ckpt = torch.load(trained_ckpt, weights_only=True)
    ckpt["config"]["env"]["observation"]["height_scan"]["nx"] = 15  # the env now gives 22 fewer inputs
    bad_cfg = tmp_path / "other_obs.pt"
    torch.save(ckpt, bad_cfg)
    _one_line_error(_run(["evaluate.py", str(bad_cfg), "--quick", "--out", str(tmp_path / "o")]),
                    "incompatible config")

    ckpt = torch.load(trained_ckpt, weights_only=True)
    ckpt["config"]["env"]["control"]["torque_limit_leg"] = 60.0
    other_robot = tmp_path / "other_robot.pt"
    torch.save(ckpt, other_robot)
    _one_line_error(_run(["evaluate.py", "--compare", trained_ckpt, str(other_robot), "--out", str(tmp_path / "c")]),
                    "same robot")


def test_policy_choice_per_method():
    cfg = C.load_config()
    env = E.WheelLeggedEnv({**cfg["env"], "terrain": {**cfg["env"]["terrain"], "mode": "flat"}}, 1)
    dims = (env.num_obs, env.num_privileged, env.history_len, env.num_actions)

    def agent(method):
        c = C.apply_overrides(cfg, [f"algorithm.method={method}", "algorithm.world_model='off'",
                                    "algorithm.momentum_target=false"])
        return dynawm.Agent(c, *dims)

    assert ev.choose_policy(agent("rma"), None) == "teacher"
    assert ev.choose_policy(agent("robust"), None) == "student"
    assert ev.choose_policy(agent("cts"), None) == "student"
    with pytest.raises(report.EvalError, match="no student encoder"):
        ev.choose_policy(agent("rma"), "student")
    with pytest.raises(report.EvalError, match="no teacher encoder"):
        ev.choose_policy(agent("robust"), "teacher")


def test_run_stairs_outcomes_on_the_real_env(trained_ckpt, monkeypatch):
    # Scripted policies through the real env. Zero actions leave the wheels unpowered: the biped
    # tips over in ~0.7 s (a fall), but a 0.3 s time limit comes first (a stall); legs driven to
    # their limits fold the robot onto the ground (a fall).
    cfg, agent, ckpt = checkpoint.load_checkpoint(trained_ckpt)
    lanes = [report._lane(0.32, 0.16, 10)]
    for action, cap, expected in ((0.0, 0.3, metrics.OUTCOME_STALLED), (0.0, 3.0, metrics.OUTCOME_FELL),
                                  (10.0, 3.0, metrics.OUTCOME_FELL)):
        monkeypatch.setattr(ev, "make_actor", lambda agent, policy, a=action: (
            lambda obs, active=None: np.full((obs["obs"].shape[0], 8), a, np.float32)))
        out = ev.run_stairs(agent, "student", ckpt, cfg["env"], lanes, 2, 0.5, 0, max_time_s=cap)
        assert list(out["outcome"]) == [expected] * 2, (action, cap, out["outcome"])
        if expected == metrics.OUTCOME_STALLED:
            assert np.allclose(out["time_s"], cap)  # decided exactly at the capped time limit
        else:
            assert (out["time_s"] < cap).all()
        assert np.isnan(out["motion"]["e_smooth"]).all()  # never reached the climb window

    # Spawned inside the climb window (0.1 m before the first riser), the same robot's steps count.
    scene = ev.stairs_scene()
    monkeypatch.setattr(ev, "stairs_scene", lambda: {**scene, "start_x": scene["run_up"] - 0.1})
    monkeypatch.setattr(ev, "make_actor", lambda agent, policy: (
        lambda obs, active=None: np.zeros((obs["obs"].shape[0], 8), np.float32)))
    out = ev.run_stairs(agent, "student", ckpt, cfg["env"], lanes, 2, 0.5, 0, max_time_s=0.3)
    for key in ("e_smooth", "e_acc", "e_engy"):
        assert np.isfinite(out["motion"][key]).all() and (out["motion"][key] > 0).all(), key


def test_run_flat_counts_falls_and_tracking(trained_ckpt):
    """A policy that holds the default pose cannot balance: every robot falls, and tracking is
    measured only before the fall."""
    cfg, agent, ckpt = ev.load_agent(trained_ckpt)

    class Still:
        method = agent.method

        def act_student(self, hist, obs):
            import torch
            return torch.zeros(obs.shape[0], 8)

    res = ev.flat_means(ev.run_flat(Still(), "student", ckpt, cfg["env"], 6, seed=0))
    assert res["fell"] == pytest.approx(100.0)
    assert 0.0 < res["tracking_lin_vel"] < 1.0


def test_compare_names_a_changed_robot_xml(trained_ckpt):
    ckpt = torch.load(trained_ckpt, weights_only=True)
    assert ckpt["robot_sha1"] == checkpoint.robot_sha1()
    sig = checkpoint.robot_signature(ckpt)
    changed = {**sig, "robot_sha1": "0" * 40}
    older = {**sig, "robot_sha1": None}            # a checkpoint written before the field existed
    mk = lambda robot, name: {"robot": robot, "checkpoint": name}  # noqa: E731
    with pytest.raises(report.EvalError, match="robot_sha1"):
        report.check_same_robot([mk(sig, "a"), mk(changed, "b")])
    report.check_same_robot([mk(sig, "a"), mk(older, "b")])


def test_custom_risers_align_the_paper_columns(quick_out):
    res = json.loads((quick_out / "results.json").read_text())
    # relabel the quick grid as risers {0.04, 0.12}: 0.04 m takes the 0.16 m cells, 0.12 m stays
    grid = [c for c in res["success"]["grid"] if c["riser"] in (0.12, 0.16)]
    for c in grid:
        c["riser"] = 0.04 if c["riser"] == 0.16 else 0.12
    res["success"]["grid"] = grid
    res["success"]["by_riser"] = {"0.04": res["success"]["by_riser"]["0.16"], "0.12": res["success"]["by_riser"]["0.12"]}
    res["protocol"]["risers_m"] = [0.04, 0.12]
    md = report.tables_markdown([res], report.load_paper_results())
    row = next(ln for ln in md.splitlines() if ln.startswith("| Ours [quick, n = 16] | 32 cm |"))
    cols = [c.strip() for c in row.strip("|").split("|")]
    assert len(cols) == 2 + 2 + 2        # method, width, two risers of ours, two paper columns
    assert cols[4:] == ["–", "100.0 ± 0.0"]   # no paper number at 4 cm; the paper's 32 cm x 12 cm cell
    other = json.loads((quick_out / "results.json").read_text())
    with pytest.raises(report.EvalError, match="different Table II risers"):
        report.tables_markdown([res, other], report.load_paper_results())


def test_bad_risers_fail_with_one_line(trained_ckpt, tmp_path):
    r = _run(["evaluate.py", trained_ckpt, "--quick", "--risers", "0.04,abc", "--out", str(tmp_path / "o")])
    assert r.returncode == 2 and "--risers" in r.stderr and "Traceback" not in r.stderr
    r = _run(["evaluate.py", trained_ckpt, "--probe-only", "--risers", "0.04", "--out", str(tmp_path / "o")])
    assert r.returncode == 2 and "--probe-only does not run" in r.stderr and "Traceback" not in r.stderr


def test_scene_holds_heading_where_training_used_heading_commands():
    cfg = C.load_config()["env"]
    c = ev.scene_env_cfg(cfg, [report._lane(0.3, 0.12, 10)], 0.5, 30.0)
    assert c["commands"]["heading"] == [0.0, 0.0] and c["commands"]["ang_vel_z"] == cfg["commands"]["ang_vel_z"]
    e = E.WheelLeggedEnv(c, 2, seed=0)
    e.reset()
    e._qpos[:, 3:7] = [np.cos(0.1), 0.0, 0.0, np.sin(0.1)]    # yaw 0.2 rad to the left of the lane
    e.batch.forward()
    e._refresh_state()
    e._update_heading_command()
    assert e.commands[:, 1] == pytest.approx([-0.1, -0.1], abs=1e-6)   # 0.5/s x (0 - 0.2 rad)
    assert e.commands[:, 0] == pytest.approx([0.5, 0.5])
    cfg["commands"]["heading_command"] = False
    c = ev.scene_env_cfg(cfg, [report._lane(0.3, 0.12, 10)], 0.5, 30.0)
    assert c["commands"]["ang_vel_z"] == [0.0, 0.0]


def test_compare_labels_are_made_distinct_for_one_method():
    rows = [{"method_label": "Ours", "checkpoint": "/x/runs/a/checkpoints/last.pt", "iteration": 816},
            {"method_label": "Ours", "checkpoint": "/x/checkpoints/dynawm.pt", "iteration": 600},
            {"method_label": "CTS", "checkpoint": "/x/checkpoints/cts.pt", "iteration": 600}]
    got = [r["method_label"] for r in report.distinct_labels(rows)]
    assert got == ["Ours [0: a @ 816]", "Ours [1: dynawm @ 600]", "CTS"]
    assert rows[0]["method_label"] == "Ours"      # the inputs are not changed


SHIPPED = sorted(f for f in os.listdir(os.path.join(ROOT, "checkpoints")) if f.endswith(".pt"))
# docs/experiments.md; the others 600
SHIPPED_ITERATION = {"dynawm.pt": 2650, "cts.pt": 2650, "dynawm-field2.pt": 2950, "dynawm-hop.pt": 3100,
                     "cts-hop.pt": 3100, "dynawm-hop-field.pt": 3700, "cts-hop-field.pt": 3700}


@pytest.mark.parametrize("name", SHIPPED)
def test_shipped_checkpoint_is_slim_and_its_policy_balances(name):
    # docs/experiments.md: every shipped policy loads with today's code (config.LEGACY_VALUES fills newer keys)
    path = os.path.join(ROOT, "checkpoints", name)
    assert os.path.getsize(path) < 4e6
    cfg, agent, ckpt = ev.load_agent(path)
    assert "optimizer" not in ckpt and ckpt["iteration"] == SHIPPED_ITERATION.get(name, 600)
    c = cfg["env"]
    c["terrain"]["mode"] = "flat"
    c["randomization"]["enabled"] = False
    c["observation"]["noise"]["enabled"] = False
    env = ev.make_env(c, 8, 0, ckpt)
    act = ev.make_actor(agent, ev.choose_policy(agent, None))
    obs = env.reset()
    fell = np.zeros(8, bool)
    for _ in range(100):          # 2 s; with zero actions all 8 tip over within 0.74 s
        obs, _, done, info = env.step(act(obs))
        fell |= done & ~info["time_outs"]
    assert not fell.any()


def test_reference_hop_climbs_where_the_teacher_alone_stalls(tmp_path):
    # the shipped teacher alone stops at a 12 cm box riser (docs/experiments.md); with the reference hop its two robots
    # (noise off: alike) land on a tread. Zones below -1 m switch the reference off, and so does β_mix = 0.
    ckpt = os.path.join(ROOT, "checkpoints", "dynawm-paper.pt")
    base = ["evaluate.py", ckpt, "--reference-hop", "--agents", "2", "--risers", "0.12", "--set", "env.sim.nthread=1"]
    rows = {}
    for name, extra in (("on", ["--hop-mix", "0,1"]), ("off", ["--set", "env.rewards.hop_ref_zones=[-1.0,-1.0,-1.0]"])):
        r = _run([*base, *extra, "--out", str(tmp_path / name)])
        assert r.returncode == 0, r.stderr[-2000:]
        rows[name] = json.loads((tmp_path / name / "reference_hop.json").read_text())["rows"]
        assert all(row["riser_m"] == 0.12 and row["robots"] == 2 for row in rows[name])
    (off,), (mix0, on) = rows["off"], rows["on"]
    assert off["hop_mix"] == 1.0 and (mix0["hop_mix"], on["hop_mix"]) == (0.0, 1.0)
    for row in (off, mix0):                   # the teacher alone: stalls at the riser, nobody falls
        assert row["mean_treads"] == 0.0 and row["fell"] == 0.0
        assert row["fell_nose_down"] is None and row["fall_vx_m_s"] is None
    assert on["reached_first"] == 1.0
    if on["fell"]:                            # the fall's pitch and speed come from the step before it
        assert on["fell_nose_down"] in (0.0, 0.5, 1.0) and abs(on["fall_vx_m_s"]) < 10.0
    r = _run([*base, "--policy", "student"])
    assert r.returncode == 2 and "--reference-hop plays over the teacher alone" in r.stderr
    for bad in (["--hop-mix", "0,1.5"], ["--hop-mix", "0.5,0.5"]):
        r = _run([*base, *bad])
        assert r.returncode == 2 and "--hop-mix: distinct weights in [0, 1]" in r.stderr
    for alone in ("0.5", "1"):
        r = _run(["evaluate.py", ckpt, "--hop-mix", alone])
        assert r.returncode == 2 and "--hop-mix goes with --reference-hop" in r.stderr


def test_shipped_hop_teacher_climbs_a_12cm_box_flight_alone(tmp_path):
    # docs/experiments.md, the anneal: the teacher of dynawm-hop.pt, with no reference (β_mix = 0),
    # reaches the top of a 12 cm flight of 6 box steps, where the teacher of dynawm-paper.pt stalls (test above)
    ckpt = os.path.join(ROOT, "checkpoints", "dynawm-hop.pt")
    r = _run(["evaluate.py", ckpt, "--reference-hop", "--hop-mix", "0", "--agents", "2", "--risers", "0.12",
              "--set", "env.sim.nthread=1", "--out", str(tmp_path)])
    assert r.returncode == 0, r.stderr[-2000:]
    (row,) = json.loads((tmp_path / "reference_hop.json").read_text())["rows"]
    assert row["hop_mix"] == 0.0 and row["robots"] == 2 and row["reached_top"] == 1.0


def test_reference_hop_ends_a_trial_at_the_landing_s_end_not_in_a_fall():
    # the shipped hop teacher alone climbs 8 cm and drives on; with a 0.5 m top landing (end at x = 2 + 6 * 0.32
    # + 0.5 = 4.42 m) it reaches the end within the 14 s, and the 48 cm drop off the edge used to count as a fall
    agent, ckpt, c = shipped_one_thread("dynawm-hop.pt")
    res = hop_check.run_reference_hop(agent, ckpt, c, [0.08], 2, 0, overrides=["env.terrain.stairs.landing=0.5"],
                                      mixes=(0.0,))
    assert list(res["treads"]) == [6, 6] and not res["fell"].any()


def test_evaluation_envs_have_no_stall_termination():
    # dynawm-hop.pt trained with stall_time_s 3 (a practice-stage aid); in a test a robot whose stall timer has run
    # past it must not end its episode as a fall (docs/choices.md)
    agent, ckpt, c = shipped_one_thread("dynawm-hop.pt")
    assert c["termination"]["stall_time_s"] == 3.0
    env = ev.make_env(ev.scene_env_cfg(c, [report._lane(0.32, 0.12, 6)], 0.5, 5.0), 2, 0, ckpt)
    assert env.cfg["termination"]["stall_time_s"] == 0.0
    obs = env.reset()
    env.stall_timer[:] = 10.0
    _, _, done, _ = env.step(ev.make_actor(agent, "student")(obs))
    assert not done.any()


def shipped_one_thread(name):
    """(agent, ckpt, its env config on one MuJoCo thread) of a shipped checkpoint."""
    cfg, agent, ckpt = ev.load_agent(os.path.join(ROOT, "checkpoints", name))
    return agent, ckpt, {**cfg["env"], "sim": {**cfg["env"]["sim"], "nthread": 1}}


# the shipped policies whose students climb (docs/experiments.md)
CLIMBERS = ["dynawm-hop.pt"]


@pytest.mark.parametrize("name", CLIMBERS)
def test_shipped_hop_student_climbs_the_table_ii_flights(name):
    # docs/experiments.md, the student: the deployed students of the hop policies (blind: encoder on 5 steps of
    # proprioception) climb 12 and 16 cm flights of 10 box steps on 32 cm treads, as Table II counts success;
    # dynawm-paper.pt's student reaches no 12 cm flight (docs/experiments.md)
    agent, ckpt, env_cfg = shipped_one_thread(name)
    lanes = [report._lane(0.32, 0.12, 10), report._lane(0.32, 0.16, 10)]
    out = ev.run_stairs(agent, "student", ckpt, env_cfg, lanes, 2, 0.5, 0)
    assert list(out["outcome"]) == [metrics.OUTCOME_SUCCESS] * 4, out["outcome"]


@pytest.mark.parametrize("name", CLIMBERS)
def test_shipped_hop_students_keep_their_feet_on_flat_ground(name):
    # docs/choices.md: under their training commands (forward, heading 0) the students of the climbers
    # drive 20 s on flat ground without a fall (8 robots, noise off); while the flat map ended 9 m out, 6 of
    # dynawm-hop.pt's 8 robots drove off its edge and counted as falls
    agent, ckpt, env_cfg = shipped_one_thread(name)
    out = ev.flat_means(ev.run_flat(agent, "student", ckpt, env_cfg, 8, 0))
    # and they drive: standing still under v_x 0.3-0.6 m/s tracks at exp(-8.3 v^2), 0.05-0.47 of max. dynawm-hop.pt's
    # 0.748 here on an AMD EPYC host was above 0.75 on an Intel one (MuJoCo's floating point differs between CPUs)
    assert out["fell"] == 0.0 and out["tracking_lin_vel"] > 0.7


def test_quick_of_the_shipped_climber_shows_it_climbing(tmp_path):
    # --quick runs every trial as long as the protocol does: the climber climbs a 12 cm flight (an older --quick
    # capped every trial at 4 s and reported 0 % for it), and the tables say the run was quick
    r = _run(["evaluate.py", os.path.join(ROOT, "checkpoints", "dynawm-hop.pt"), "--quick", "--risers", "0.12",
              "--no-progress", "--out", str(tmp_path)])
    assert r.returncode == 0, r.stderr[-2000:]
    res = json.loads((tmp_path / "results.json").read_text())
    cell = next(c for c in res["success"]["grid"] if c["tread"] == 0.32 and c["riser"] == 0.12)
    assert cell["success"]["mean"] > 0 and cell["robots_per_run"] == 16
    assert "quick (n = 16 robots per cell, 1 run)" in (tmp_path / "tables.md").read_text()


def test_standup_returns_prices_lying_in_the_default_pose(capsys):
    """standup_returns.py: a robot lying on its side in the default pose (no offset, commands 0) pays the orientation
    penalty in full, -10 per s x |g_xy| = 1 x 5 s = -50, and tracks the zero command: at most the two kernels' weights
    (7 + 4 per s) x 5 s = 55, at least two thirds of it (it settles as it lands); with the tracking gate (x -g_z, about
    0 on its side) it gets almost none; the reference stand-up gets it upright."""
    import recovery
    import standup_returns
    from standup_ref import StandupReference
    cfg, agent, ckpt = ev.load_agent(os.path.join(ROOT, "checkpoints", "dynawm.pt"))
    ref = StandupReference(cfg["algorithm"]["standup_ref"], ["front", "back", "left", "right"])
    w = cfg["env"]["rewards"]["scales"]
    for gate in ("none", "tracking"):
        scene = recovery.recovery_env_cfg(cfg["env"], "left", overrides=[
            "env.sim.nthread=1", "env.init.fallen_offset=0.0", f"env.rewards.upright_gate={gate}"])
        r = standup_returns.play(cfg, agent, ckpt, scene, 2, ref, "default pose", 2, 0)
        assert r["terms"]["orientation"] == pytest.approx(5.0 * w["orientation"], rel=0.02)
        tracking = r["terms"]["tracking_lin_vel"] + r["terms"]["tracking_ang_vel"]
        full = 5.0 * (w["tracking_lin_vel"] + w["tracking_ang_vel"])
        assert (0.0 <= tracking < 0.05 * full) if gate == "tracking" else (2 / 3 * full < tracking <= full), tracking
        assert r["upright"] == 0.0
    assert standup_returns.play(cfg, agent, ckpt, scene, 2, ref, "reference", 2, 0)["upright"] > 0.0
    with pytest.raises(SystemExit) as e:
        standup_returns.main([os.path.join(ROOT, "checkpoints", "dynawm.pt"), "--set", "env.no_such_key=1"])
    assert e.value.code == 2 and "unknown config key 'env.no_such_key'" in capsys.readouterr().err


def test_student_gap_bins_by_the_next_riser_and_measures_the_gap_on_the_students_states(trained_ckpt, monkeypatch):
    import student_gap as sg
    riser_x = np.array([[1.0, 1.32, np.inf], [1.0, 1.32, 1.64]])
    # 0.5 m before the first riser; 0.1 m past the first (still "next": within BEHIND_M); 0.2 m past the last
    assert sg.riser_ahead(riser_x[[0, 0, 1]], np.array([0.5, 1.1, 1.84])) == pytest.approx([0.5, -0.1, np.inf])
    assert sg.riser_ahead(riser_x[[1]], np.array([1.2])) == pytest.approx([0.12])   # 0.2 past the first: the second
    b = sg.GapBins()
    b.add(np.array([-0.3, -0.1, -0.1, 0.07, np.inf]), np.array([9.0, 1.0, 3.0, 0.5, 0.25]), np.array([9.0, 2, 4, 1, 1]))
    rows = b.rows()
    assert [r["steps"] for r in rows] == [2, 0, 0, 1, 0, 0, 0, 1]          # -0.3 is dropped, inf in the open bin
    assert rows[0]["latent_gap"] == pytest.approx(2.0) and rows[0]["action_gap"] == pytest.approx(3.0)
    assert rows[1]["latent_gap"] is None and rows[-1]["latent_gap"] == pytest.approx(0.25)

    ckpt = checkpoint.read_checkpoint(trained_ckpt)
    agent = checkpoint.build_agent(ckpt).eval()
    cfg_env = C.upgrade_config(ckpt["config"])[0]["env"]
    cfg_env["sim"]["nthread"] = 1
    # a teacher whose latent is the student's, then the student's shifted by a known vector: the gaps follow exactly
    cache, real_student = {}, agent.student_latent

    def student(h):
        cache["z"] = real_student(h)
        return cache["z"]
    monkeypatch.setattr(agent, "student_latent", student)
    for shift, want in ((0.0, 0.0), (0.5, 0.25 * agent.latent_dim)):
        monkeypatch.setattr(agent, "teacher_latent", lambda s, shift=shift: cache.pop("z") + shift)
        out = sg.run_gap(agent, ckpt, cfg_env, 0.12, 0.32, agents=2)
        filled = [r for r in out["bins"] if r["steps"]]
        assert filled and sum(r["steps"] for r in filled) > 20           # the tiny policy falls on the run-up
        for r in filled:
            assert r["latent_gap"] == pytest.approx(want, abs=1e-5)
            if shift == 0.0:
                assert r["action_gap"] == pytest.approx(0.0, abs=1e-10)
