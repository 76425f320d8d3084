"""End-to-end tests of train.py: every variant trains two tiny iterations in a subprocess and resumes;
resume == uninterrupted; Ctrl-C saves; a NaN loss stops the run naming the loss; bad input fails in one line."""
import csv
import os
import signal
import subprocess
import sys
import time

import numpy as np
import pytest
import torch

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, ROOT)
import checkpoint  # noqa: E402
import checks  # noqa: E402
import dynawm  # noqa: E402
import train  # noqa: E402

# Tiny and single-threaded: flat terrain, 8 robots (2 students), 8 steps, small nets, one core each.
TINY = ["env.terrain.mode=flat", "env.sim.nthread=1", "runner.torch_threads=1", "runner.save_interval=2",
        "runner.pc_corr_interval=1", "algorithm.num_steps=8", "algorithm.num_epochs=2",
        "algorithm.num_minibatches=2", "algorithm.student_epochs=2", "algorithm.student_minibatches=2",
        "policy.teacher_encoder=[16]", "policy.student_encoder=[16]", "policy.actor=[16]", "policy.critic=[16]",
        "policy.world_model.width=16", "policy.predictor=[8]", "policy.latent_dim=8"]
VARIANTS = [[f"--wm={wm}", f"--mt={mt}"] for wm in ("res", "resnet", "mlp", "off") for mt in ("on", "off")] + \
           [["--method=cts"], ["--method=rma"], ["--method=robust"]]
TIMING = {"wall_s", "collect_s", "update_s", "steps_per_s"}


def cmd(*args):
    sets = [a for s in TINY for a in ("--set", s)]
    return [sys.executable, os.path.join(ROOT, "train.py"), "--num-envs", "8", "--no-progress", *sets, *args]


def run(*args, timeout=120):
    env = dict(os.environ, OMP_NUM_THREADS="1")
    return subprocess.run(cmd(*args), capture_output=True, text=True, timeout=timeout, cwd=ROOT, env=env)


def rows(run_dir):
    with open(os.path.join(run_dir, "metrics.csv")) as f:
        return list(csv.DictReader(f))


def main_in_process(*args):
    """train.main in this process (torch already imported: ~4 s less than a subprocess)."""
    return train.main(["--num-envs", "8", "--no-progress", *[a for s in TINY for a in ("--set", s)], *args])


def test_every_variant_trains_and_resumes(tmp_path):
    dirs = {tuple(v): str(tmp_path / "_".join(a.strip("-").replace("=", "-") for a in v)) for v in VARIANTS}
    # The first variant through the command line, the others in this process (a subprocess costs ~8 s of imports)
    first = run(*VARIANTS[0], "--iterations", "2", "--run-dir", dirs[tuple(VARIANTS[0])])
    assert first.returncode == 0, first.stderr[-2000:]
    for variant in VARIANTS:
        d = dirs[tuple(variant)]
        if variant is not VARIANTS[0]:
            assert main_in_process(*variant, "--iterations", "2", "--run-dir", d) == 0, variant
        assert torch.load(os.path.join(d, "checkpoints", "last.pt"), weights_only=True)["iteration"] == 2
        assert main_in_process("--resume", os.path.join(d, "checkpoints", "last.pt"), "--iterations", "3",
                               "--run-dir", d) == 0, variant
        ck = torch.load(os.path.join(d, "checkpoints", "last.pt"), weights_only=True)
        assert ck["iteration"] == 3 and {"model", "optimizer", "rng", "env_state"} <= set(ck)
        cfg, agent, _ = checkpoint.load_checkpoint(os.path.join(d, "checkpoints", "final.pt"))
        r = rows(d)
        assert [int(x["iteration"]) for x in r] == [1, 2, 3], variant
        assert all(x["loss_ppo_t"] != "" and x["loss_value"] != "" for x in r), variant
        assert os.path.isfile(os.path.join(d, "curves.png")) and os.path.isfile(os.path.join(d, "config.yaml"))
        method, wm, mt = dynawm.resolve_variant(cfg["algorithm"])
        assert (r[-1].get("loss_pred", "") != "") == (wm != "off"), variant
        assert (r[-1].get("loss_moment", "") != "") == mt, variant
        assert (r[-1].get("loss_mse", "") != "") == (method in ("dynawm", "cts")), variant
        if method == "rma":
            assert agent.student_encoder is None and ck["variant"] == "rma"
        if method == "robust":
            assert agent.teacher_encoder is None and "priv_norm" not in ck["model"]


def test_resume_matches_uninterrupted_run(tmp_path):
    a, b = str(tmp_path / "a"), str(tmp_path / "b")
    assert main_in_process("--iterations", "4", "--run-dir", a) == 0
    assert main_in_process("--iterations", "2", "--run-dir", b) == 0
    assert main_in_process("--resume", os.path.join(b, "checkpoints", "last.pt"), "--iterations", "4",
                           "--run-dir", b) == 0
    ca = torch.load(os.path.join(a, "checkpoints", "last.pt"), weights_only=True)
    cb = torch.load(os.path.join(b, "checkpoints", "last.pt"), weights_only=True)
    assert ca["iteration"] == cb["iteration"] == 4
    for net in ca["model"]:
        for k, v in ca["model"][net].items():
            assert torch.equal(v, cb["model"][net][k]), f"{net}.{k} differs after resume"
    for name in ca["optimizer"]:
        for pid, st in ca["optimizer"][name]["state"].items():
            for k, v in st.items():
                assert torch.equal(v, cb["optimizer"][name]["state"][pid][k]), f"optimizer {name} {k}"
    ea, eb = checkpoint.from_saveable(ca["env_state"]), checkpoint.from_saveable(cb["env_state"])
    np.testing.assert_array_equal(ea["env"]["sim"]["qpos"], eb["env"]["sim"]["qpos"])
    assert torch.equal(ca["rng"]["torch"], cb["rng"]["torch"])
    ra, rb = rows(a), rows(b)
    assert len(ra) == len(rb) == 4
    # wall time continues across the resume: the checkpoint keeps it and metrics.csv counts on
    half_ckpt = torch.load(os.path.join(b, "checkpoints", "ckpt_000002.pt"), weights_only=True)
    assert half_ckpt["wall_s"] == pytest.approx(float(rb[1]["wall_s"]), abs=1.0)
    assert float(rb[1]["wall_s"]) < float(rb[2]["wall_s"]) < float(rb[3]["wall_s"]) <= cb["wall_s"] + 1e-6
    for x, y in zip(ra, rb):
        assert {k: v for k, v in x.items() if k not in TIMING} == {k: v for k, v in y.items() if k not in TIMING}


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM])
def test_ctrl_c_saves_and_exits_cleanly(tmp_path, sig):
    d = str(tmp_path / "c")
    proc = subprocess.Popen(cmd("--iterations", "1000", "--run-dir", d), stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, cwd=ROOT, env=dict(os.environ, OMP_NUM_THREADS="1"))
    metrics = os.path.join(d, "metrics.csv")
    deadline = time.time() + 60
    while time.time() < deadline and not (os.path.isfile(metrics) and len(rows(d)) >= 1):
        time.sleep(0.2)
    proc.send_signal(sig)
    out, err = proc.communicate(timeout=60)
    assert proc.returncode == 128 + sig, err[-2000:]              # 130 for Ctrl-C, as evaluate.py
    assert "Traceback" not in err and "interrupted: saved iteration" in err
    ck = torch.load(os.path.join(d, "checkpoints", "last.pt"), weights_only=True)
    assert ck["iteration"] == len(rows(d)) < 1000


def test_nan_loss_stops_with_the_loss_named(tmp_path, monkeypatch, capsys):
    real_step = train.WheelLeggedEnv.step
    calls = {"n": 0}

    def step(self, actions):                          # rewards turn NaN in the third iteration (8 steps each)
        obs, rew, done, info = real_step(self, actions)
        calls["n"] += 1
        return obs, (rew * np.nan if calls["n"] > 16 else rew), done, info

    monkeypatch.setattr(train.WheelLeggedEnv, "step", step)
    d = str(tmp_path / "n")
    code = main_in_process("--iterations", "5", "--run-dir", d)
    err = capsys.readouterr().err
    assert code == 1
    assert "loss_ppo is nan" in err and "at iteration 3" in err
    ck = torch.load(os.path.join(d, "checkpoints", "last.pt"), weights_only=True)
    assert ck["iteration"] == 2                       # the last good checkpoint (save_interval 2) stays
    assert len(rows(d)) == 2


def test_bad_input_fails_in_one_line(tmp_path, capsys):
    def one_line_error(*args):
        code = main_in_process(*args, "--iterations", "1", "--run-dir", str(tmp_path / "x"))
        err = capsys.readouterr().err.strip()
        assert code == 2 and len(err.splitlines()) == 1 and err.startswith("error: "), err
        return err

    assert "algorithm.taux" in one_line_error("--set", "algorithm.taux=0.9")
    assert "--method cts needs --wm off" in one_line_error("--method", "cts", "--wm", "res")
    assert "algorithm.hop_mix_iterations must be [start, end]" in one_line_error(
        "--set", "algorithm.hop_mix=0.5", "--set", "algorithm.hop_mix_iterations=[10,0]")
    assert "algorithm.standup_ref='nope.json': no such file" in one_line_error(
        "--set", "algorithm.standup_mix=0.5", "--set", "algorithm.standup_ref=nope.json")
    (tmp_path / "junk.pt").write_text("junk")
    assert "not a DynaWM checkpoint" in one_line_error("--resume", str(tmp_path / "junk.pt"))
    assert "not found" in one_line_error("--resume", str(tmp_path / "missing.pt"))
    # the subprocess path prints the same single line and no traceback
    proc = run("--set", "policy.nope=1", "--iterations", "1", "--run-dir", str(tmp_path / "y"))
    assert proc.returncode == 2 and proc.stderr.strip() == "error: unknown config key 'policy.nope'"


def test_paper_profile_and_flags_resolve():
    args = train.parse_args(["--profile", "paper", "--wm", "mlp", "--mt", "off", "--seed", "7"])
    cfg = train.resolve_config(args)
    assert cfg["runner"]["num_envs"] == 4000 and cfg["algorithm"]["student_every"] == 4       # 3000/1000
    assert cfg["policy"]["actor"] == [512, 256, 128] and cfg["policy"]["teacher_encoder"] == [512, 256]
    assert cfg["algorithm"]["world_model"] == "mlp" and cfg["algorithm"]["momentum_target"] is False
    assert cfg["runner"]["seed"] == 7
    cts = train.resolve_config(train.parse_args(["--method", "cts"]))
    assert dynawm.variant_name(cts) == "cts"
    with pytest.raises(train.ConfigError, match="unknown profile"):
        train.resolve_config(train.parse_args(["--profile", "nope"]))
    flat = train.resolve_config(train.parse_args(["--schedule", "flat", "--max-minutes", "30"]))
    assert flat["env"]["terrain"]["mode"] == "flat" and flat["runner"]["num_envs"] == 512
    assert flat["runner"]["max_wall_min"] == 30.0
    for bad in ("-1", "0"):
        with pytest.raises(train.ConfigError, match=r"runner.max_wall_min=-?[0-9.]+: must lie in \(0.0, ∞\)"):
            train.resolve_config(train.parse_args(["--max-minutes", bad]))


def test_time_limit_saves_a_final_checkpoint_and_stops(tmp_path, capsys):
    d = str(tmp_path / "t")
    # 1e-5 min = 0.6 ms: below one tiny iteration, so the run stops after its first iteration of 1000
    assert main_in_process("--max-minutes", "1e-5", "--iterations", "1000", "--run-dir", d) == 0
    assert "time limit:" in capsys.readouterr().err
    last = os.path.join(d, "checkpoints", "last.pt")
    ck = torch.load(last, weights_only=True)
    assert ck["iteration"] == 1 and ck["wall_s"] >= 6e-4 and ck["config"]["runner"]["max_wall_min"] == 1e-5
    assert torch.load(os.path.join(d, "checkpoints", "final.pt"), weights_only=True)["iteration"] == 1
    assert [int(r["iteration"]) for r in rows(d)] == [1]
    # a resume under the same limit has nothing left to do; a larger limit continues
    assert main_in_process("--resume", last, "--iterations", "1000", "--run-dir", d) == 0
    assert "nothing to do" in capsys.readouterr().err and len(rows(d)) == 1
    assert main_in_process("--resume", last, "--max-minutes", "10", "--iterations", "2", "--run-dir", d) == 0
    assert [int(r["iteration"]) for r in rows(d)] == [1, 2]


def test_plot_overlays_runs_and_names_a_missing_one(tmp_path, capsys):
    cols = ["iteration", "ep_return", "terrain_level", "terrain_level_stairs_up", "loss_pred", "pc_corr_teacher"]
    for name, offset in (("a", 0.0), ("b", 1.0)):
        d = tmp_path / name
        d.mkdir()
        with open(d / "metrics.csv", "w", newline="") as f:
            w = csv.writer(f)
            w.writerow(cols)
            for it in range(1, 6):
                w.writerow([it, it + offset, 0.5 * it, 0.2 * it, 1.0 / it, ""])   # PC-corr not logged yet
    out = tmp_path / "cmp.png"
    assert train.main(["--plot", str(tmp_path / "a"), str(tmp_path / "b"), "--out", str(out)]) == 0
    assert out.stat().st_size > 10_000
    assert train.main(["--plot", str(tmp_path / "a"), str(tmp_path / "nope")]) == 2
    assert "no metrics.csv in" in capsys.readouterr().err


def two_iterations(tmp_path, capsys):
    """A 2-iteration run in tmp_path/d: (its last.pt, that checkpoint loaded, a second run folder tmp_path/e)."""
    d = str(tmp_path / "d")
    assert main_in_process("--iterations", "2", "--run-dir", d) == 0
    last = os.path.join(d, "checkpoints", "last.pt")
    capsys.readouterr()
    return last, torch.load(last, weights_only=True), str(tmp_path / "e")


def test_new_env_resume_continues_networks_on_another_terrain(tmp_path, capsys):
    last, before, e = two_iterations(tmp_path, capsys)
    # a changed terrain cannot take the saved robot states: one line naming --new-env
    code = main_in_process("--resume", last, "--set", "env.terrain.mode=curriculum",
                           "--set", "env.terrain.tile_size=2.0", "--iterations", "3", "--run-dir", e)
    err = capsys.readouterr().err.strip()
    assert code == 2 and "another terrain" in err and "--new-env" in err and len(err.splitlines()) == 1, err
    assert main_in_process("--new-env", "--iterations", "3", "--run-dir", e) == 2
    assert "--new-env needs --resume" in capsys.readouterr().err
    # with --new-env: iteration, optimizers and networks continue (one more update), the env is the new one
    assert main_in_process("--resume", last, "--new-env", "--set", "env.terrain.mode=curriculum",
                           "--set", "env.terrain.tile_size=2.0", "--iterations", "3", "--run-dir", e) == 0
    after = torch.load(os.path.join(e, "checkpoints", "last.pt"), weights_only=True)
    assert after["iteration"] == 3 and after["config"]["env"]["terrain"]["mode"] == "curriculum"
    adam = after["optimizer"]["ppo"]["state"][0]["step"]
    assert float(adam) == float(before["optimizer"]["ppo"]["state"][0]["step"]) + 2 * 2   # epochs x minibatches
    assert [int(r["iteration"]) for r in rows(e)] == [3]


def test_resume_fills_keys_added_since_with_their_old_values(tmp_path, capsys):
    d = str(tmp_path / "d")
    assert main_in_process("--iterations", "1", "--run-dir", d) == 0
    last = os.path.join(d, "checkpoints", "last.pt")
    ck = torch.load(last, weights_only=True)
    for key in ("base_config", "overrides", "stage"):             # as written before schedules existed
        del ck[key]
    del ck["config"]["runner"]["schedule"], ck["config"]["schedules"]
    del ck["config"]["env"]["terrain"]["stairs_geometry"]      # as written before these keys existed
    del ck["config"]["env"]["rewards"]["scales"]["stairs_air_time"]
    del ck["env_state"]["env"]["wheel_air_time"]
    torch.save(ck, last)
    capsys.readouterr()
    assert main_in_process("--resume", last, "--iterations", "2", "--run-dir", d) == 0
    err = capsys.readouterr().err
    assert "env.terrain.stairs_geometry" in err and "env.rewards.scales.stairs_air_time" in err
    assert "runner.schedule" in err                              # one stage to runner.iterations
    cfg = torch.load(last, weights_only=True)["config"]
    assert cfg["env"]["terrain"]["stairs_geometry"] == "heightfield"    # what it trained on
    assert cfg["env"]["rewards"]["scales"]["stairs_air_time"] == 0.0


def test_resume_can_switch_on_the_reference_hop_imitation(tmp_path):
    d = str(tmp_path / "d")
    assert main_in_process("--iterations", "1", "--run-dir", d) == 0
    last = os.path.join(d, "checkpoints", "last.pt")
    assert "hop_bc" not in torch.load(last, weights_only=True)["optimizer"]
    # the older checkpoint has no 'hop_bc' optimizer: the resume starts it afresh, logs its loss and saves it
    assert main_in_process("--resume", last, "--set", "algorithm.hop_bc_coef=1.0", "--iterations", "2",
                           "--run-dir", d) == 0
    ck = torch.load(last, weights_only=True)
    assert "hop_bc" in ck["optimizer"] and ck["config"]["algorithm"]["hop_bc_coef"] == 1.0
    assert rows(d)[-1]["loss_hop_bc"] == "0.0"          # flat ground: no riser, no reference, zero loss
    # switching the imitation to the actor alone starts its optimizer afresh, over the actor's tensors only
    n_all = len(ck["optimizer"]["hop_bc"]["param_groups"][0]["params"])
    assert main_in_process("--resume", last, "--set", "algorithm.hop_bc_actor_only=true", "--iterations", "3",
                           "--run-dir", d) == 0
    ck = torch.load(last, weights_only=True)
    assert 0 < len(ck["optimizer"]["hop_bc"]["param_groups"][0]["params"]) < n_all


def test_resume_can_add_the_standup_actor_as_a_copy_of_the_actor(tmp_path, capsys):
    d = str(tmp_path / "d")
    assert main_in_process("--iterations", "1", "--run-dir", d) == 0
    last = os.path.join(d, "checkpoints", "last.pt")
    old = torch.load(last, weights_only=True)["model"]["actor"]
    # at α_ppo = 0 nothing moves: the added stand-up actor is the checkpoint's actor, its σ too
    assert main_in_process("--resume", last, "--set", "policy.standup_actor_tilt=0.6", "--set", "algorithm.lr_ppo=0.0",
                           "--set", "algorithm.desired_kl=null", "--iterations", "2", "--run-dir", d) == 0
    ck = torch.load(last, weights_only=True)
    added = ck["model"]["standup_actor"]
    assert set(added) == set(old) and "log_std" in added
    assert all(torch.equal(added[k], old[k]) for k in added)
    # a resume cannot drop it: one line naming the network
    capsys.readouterr()
    assert main_in_process("--resume", last, "--set", "policy.standup_actor_tilt=0.0", "--iterations", "3",
                           "--run-dir", d) == 2
    err = capsys.readouterr().err.strip()
    assert "standup_actor" in err and len(err.splitlines()) == 1, err


def test_new_student_keeps_the_teacher_and_redraws_the_student(tmp_path, capsys):
    last, before, e = two_iterations(tmp_path, capsys)
    longer = ["--set", "env.observation.history_len=7", "--iterations", "3", "--run-dir", e]
    # a longer history does not fit the saved student: one line naming the key and --new-student
    assert main_in_process("--resume", last, "--new-env", *longer) == 2
    err = capsys.readouterr().err.strip()
    assert "env.observation.history_len=5, this run 7" in err and "--new-student" in err and len(err.splitlines()) == 1, err
    assert main_in_process("--resume", last, "--new-student", *longer) == 2
    assert "--new-student needs --resume and --new-env" in capsys.readouterr().err
    # with --new-student: the teacher side continues its weights and Adam state, the student restarts
    assert main_in_process("--resume", last, "--new-env", "--new-student", *longer) == 0
    after = torch.load(os.path.join(e, "checkpoints", "last.pt"), weights_only=True)
    w = lambda ck, net: next(iter(ck["model"][net].values()))
    assert w(after, "student_encoder").shape[1] == 7 * w(before, "student_encoder").shape[1] // 5
    step = lambda ck, k: float(ck["optimizer"][k]["state"][0]["step"])
    assert step(after, "ppo") == step(before, "ppo") + 2 * 2               # one more update: epochs x minibatches
    assert step(after, "student") == 2 * 2                                 # a fresh Adam: one update's steps
    assert after["config"]["env"]["observation"]["history_len"] == 7
    # kept networks moved by at most 4 Adam steps (|Δ| ≤ lr ≈ 1e-3 each), not re-drawn (|Δ| ~ 0.1 … 1)
    for net in ("teacher_encoder", "actor", "critic", "world_model"):
        assert max((after["model"][net][k] - v).abs().max() for k, v in before["model"][net].items()) < 0.05, net


def test_slim_checkpoint_fine_tunes_with_new_env_and_fresh_optimizers(tmp_path, capsys):
    last, before, e = two_iterations(tmp_path, capsys)
    slim = str(tmp_path / "slim.pt")
    checkpoint.main(["--slim", last, slim])
    capsys.readouterr()
    # no saved robot states or Adam moments: a plain resume is refused in one line naming --new-env
    assert main_in_process("--resume", slim, "--iterations", "3", "--run-dir", e) == 2
    err = capsys.readouterr().err.strip()
    assert "slim checkpoint" in err and "--new-env" in err and len(err.splitlines()) == 1, err
    assert not os.path.exists(e)
    assert main_in_process("--resume", slim, "--new-env", "--iterations", "3", "--run-dir", e) == 0
    after = torch.load(os.path.join(e, "checkpoints", "last.pt"), weights_only=True)
    assert after["iteration"] == 3
    for k in after["optimizer"]:                                    # every Adam afresh: one update's steps
        if after["optimizer"][k]["state"]:
            assert float(after["optimizer"][k]["state"][0]["step"]) == 2 * 2, k
    # the networks continue (4 Adam steps of |Δ| ≤ lr each), not re-drawn; the normalizers keep counting
    for net in ("teacher_encoder", "student_encoder", "actor", "critic", "world_model"):
        assert max((after["model"][net][k] - v).abs().max() for k, v in before["model"][net].items()) < 0.05, net
    count = lambda ck: float(next(v for k, v in ck["model"]["obs_norm"].items() if "count" in k))
    assert count(after) > count(before)


def test_the_in_training_check_writes_its_columns_and_panel(tmp_path):
    """One iteration with runner.check_interval=1: teacher and student on 12 / 16 cm box stairs (26 / 32 cm treads)
    and on flat ground, 16 and 32 robots: percentages in [0, 100], v_x tracking in [0, 1], and curves.png drawn."""
    d = str(tmp_path / "run")
    assert main_in_process("--iterations", "1", "--run-dir", d, "--set", "runner.check_interval=1") == 0
    row = rows(d)[0]
    cols = [c for c in row if c.startswith("check_") and c != "check_s"]
    assert sorted(cols) == sorted(checks.check_columns(["teacher", "student"])) and float(row["check_s"]) > 0
    for c in cols:
        v = float(row[c])
        assert 0.0 <= v <= (1.0 if c.endswith("_vx") else 100.0), c
    assert os.path.getsize(os.path.join(d, "curves.png")) > 0
    assert not [c for c in rows(_tiny_run(tmp_path))[0] if c.startswith("check_")]   # 0: no check, no column


def test_the_check_of_a_saved_checkpoint_prints_its_columns(tmp_path, capsys):
    """python checks.py CKPT --agents 2 --policy student: one line, the checkpoint's iteration and the student's
    columns alone; --agents 0 and a missing file are one line, exit 2, before any check."""
    d = _tiny_run(tmp_path)
    ckpt = os.path.join(d, "checkpoints", "last.pt")
    assert checks.main([ckpt, "--agents", "2", "--policy", "student"]) == 0
    out = capsys.readouterr().out.split()
    assert out[:2] == [ckpt, "1"]
    assert sorted(c.split("=")[0] for c in out[2:]) == sorted(checks.check_columns(["student"]))
    with pytest.raises(SystemExit) as e:
        checks.main([ckpt, "--agents", "0"])
    assert e.value.code == 2 and "--agents must be >= 1, got 0" in capsys.readouterr().err
    with pytest.raises(SystemExit) as e:                  # a missing file: before the first check runs
        checks.main([ckpt, str(tmp_path / "missing.pt")])
    captured = capsys.readouterr()
    assert e.value.code == 2 and "checkpoint not found" in captured.err and not captured.out


def _tiny_run(tmp_path):
    d = str(tmp_path / "nocheck")
    assert main_in_process("--iterations", "1", "--run-dir", d, "--set", "runner.check_interval=0") == 0
    return d


def test_episode_stats_report_the_student_group_apart():
    stats = train.EpisodeStats(4, is_student=[True, False, False, False])
    info = {"episode": {}, "num_unstable": 0, "terrain_level": 0.0}
    stats.on_step(None, np.array([1.0, 2.0, 3.0, 4.0]), np.zeros(4, bool), info)
    stats.on_step(None, np.array([1.0, 1.0, 1.0, 1.0]), np.array([True, True, False, False]), info)
    row = stats.row({})
    assert row["episodes"] == 2 and row["ep_return"] == 2.5 and row["ep_return_student"] == 2.0
    stats.reset_iteration()                                        # next iteration: only teachers finish
    stats.on_step(None, np.array([5.0, 5.0, 5.0, 5.0]), np.array([False, False, True, False]), info)
    row = stats.row({})
    assert row["ep_return"] == 9.0 and row["ep_return_student"] == ""
    assert "ep_return_student" not in train.EpisodeStats(2).row({})   # no student group (rma, robust)


def test_runs_started_in_the_same_second_get_their_own_folders(tmp_path):
    """The default run folder is named by the second it starts in: a second claim of that name gets `-2`, a third
    `-3`, and the folder that was there is left as it was."""
    base = str(tmp_path / "20261225-033608-dynawm-res-mt")
    assert train.claim_fresh_dir(base) == base
    open(os.path.join(base, "metrics.csv"), "w").close()
    assert train.claim_fresh_dir(base) == base + "-2"
    assert train.claim_fresh_dir(base) == base + "-3"
    assert os.listdir(base) == ["metrics.csv"] and os.listdir(base + "-2") == []
