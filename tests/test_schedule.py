"""Training schedules (schedule.py, train.py): stage overrides at the boundaries, the env rebuilt or carried
over as declared, resume across a boundary and mid-stage equal to an uninterrupted run, malformed schedules
refused in one line before any work."""
import csv
import os
import subprocess
import sys

import pytest
import torch
import yaml

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, ROOT)
import config as C  # noqa: E402
import schedule  # noqa: E402
import train  # noqa: E402

# 16 robots (4 students), tiny nets, one core; the terrain comes from the stages
TINY = ["env.sim.nthread=1", "runner.torch_threads=1", "runner.save_interval=3", "runner.pc_corr_interval=0",
        "algorithm.num_steps=8", "algorithm.num_epochs=2", "algorithm.num_minibatches=2",
        "algorithm.student_epochs=2", "algorithm.student_minibatches=2", "policy.teacher_encoder=[16]",
        "policy.student_encoder=[16]", "policy.actor=[16]", "policy.critic=[16]", "policy.world_model.width=16",
        "policy.predictor=[8]", "policy.latent_dim=8"]
# a: flat ground; b: the same ground, robots carried over, other weights; c: box-stair lanes, robots reset
TINY_SCHEDULE = [
    {"name": "a", "until": 2, "new_env": False, "set": ["env.terrain.mode=flat", "algorithm.entropy_coef=0.02"]},
    {"name": "b", "until": 4, "new_env": False,
     "set": ["algorithm.entropy_coef=0.03", "env.rewards.scales.orientation=-5.0"]},
    {"name": "c", "until": 6, "new_env": True,
     "set": ["env.terrain.mode=stairs", "env.terrain.stairs.flat_field_columns=1", "env.episode_length_s=5.0"]},
]
TIMING = {"wall_s", "collect_s", "update_s", "steps_per_s"}


def write_config(tmp_path, stages=TINY_SCHEDULE, name="tiny") -> str:
    path = str(tmp_path / f"{name}.yaml")
    with open(path, "w") as f:
        yaml.safe_dump({"schedules": {name: stages}}, f)
    return path


def run(config, *args, schedule="tiny"):
    sets = [a for s in TINY for a in ("--set", s)]
    cmd = [sys.executable, os.path.join(ROOT, "train.py"), "--config", config, "--schedule", schedule,
           "--num-envs", "16", "--no-progress", *sets, *args]
    return subprocess.run(cmd, capture_output=True, text=True, timeout=300, cwd=ROOT,
                          env=dict(os.environ, OMP_NUM_THREADS="1"))


def run_in_process(config, *args, schedule="tiny") -> int:
    """train.main in this process: the same run as `run` without a subprocess's ~8 s of imports."""
    sets = [a for s in TINY for a in ("--set", s)]
    return train.main(["--config", config, "--schedule", schedule, "--num-envs", "16", "--no-progress", *sets, *args])


def rows(run_dir):
    with open(os.path.join(run_dir, "metrics.csv")) as f:
        return list(csv.DictReader(f))


def load(run_dir, name):
    return torch.load(os.path.join(run_dir, "checkpoints", name), weights_only=True)


def same_weights(a, b) -> bool:
    return all(torch.equal(a["model"][n][k], b["model"][n][k]) for n in a["model"] for k in a["model"][n])


def test_stages_apply_at_boundaries_and_resume_equals_uninterrupted(tmp_path):
    config = write_config(tmp_path)
    full, part = str(tmp_path / "full"), str(tmp_path / "part")
    proc = run(config, "--run-dir", full)
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert "schedule tiny: a to 2, b to 4, c to 6" in proc.stderr
    assert [r["stage"] for r in rows(full)] == ["a", "a", "b", "b", "c", "c"]

    # each stage's checkpoint holds that stage's config: overrides cumulative, the run's own --set on top
    a, b, c = (load(full, f"stage_{s}.pt") for s in "abc")
    assert [ck["iteration"] for ck in (a, b, c)] == [2, 4, 6] and [ck["stage"] for ck in (a, b, c)] == list("abc")
    assert [ck["config"]["algorithm"]["entropy_coef"] for ck in (a, b, c)] == [0.02, 0.03, 0.03]
    assert [ck["config"]["env"]["rewards"]["scales"]["orientation"] for ck in (a, b, c)] == [-10.0, -5.0, -5.0]
    assert [ck["config"]["env"]["terrain"]["mode"] for ck in (a, b, c)] == ["flat", "flat", "stairs"]
    assert all(ck["hop_mix_anneal"] == {"held": 0, "ema": None, "best": None} for ck in (a, b, c))  # no mix here
    assert all(ck["config"]["algorithm"]["num_steps"] == 8 for ck in (a, b, c))
    # b carried the robots over (the episode clocks ran on from a), c rebuilt the terrain and reset them all
    steps_a, steps_b, steps_c = (ck["env_state"]["env"]["episode_step"] for ck in (a, b, c))
    assert steps_b.max() > 2 * 8 and steps_c.max() <= 2 * 8
    sums = [ck["env_state"]["env"]["terrain_checksum"] for ck in (a, b, c)]
    assert sums[0] == sums[1] != sums[2]
    # optimizers go on across the boundaries: Adam's step count is 6 iterations x 2 epochs x 2 minibatches
    assert float(c["optimizer"]["ppo"]["state"][0]["step"]) == 6 * 2 * 2

    # stopped at the end of b, resumed from stage_b.pt across the boundary into c: the same run
    # (--iterations is the run's own setting, kept on --resume as --set is: the resume raises it again)
    assert run_in_process(config, "--iterations", "4", "--run-dir", part) == 0
    assert run_in_process(config, "--resume", os.path.join(part, "checkpoints", "stage_b.pt"), "--iterations", "6",
                          "--run-dir", part) == 0
    assert same_weights(load(full, "last.pt"), load(part, "last.pt"))
    strip = lambda rs: [{k: v for k, v in r.items() if k not in TIMING} for r in rs]  # noqa: E731
    assert strip(rows(full)) == strip(rows(part))

    # resumed mid-stage (ckpt_000003.pt, inside b): the same run too
    mid = str(tmp_path / "mid")
    os.makedirs(os.path.join(mid, "checkpoints"))
    ck3 = os.path.join(mid, "checkpoints", "ckpt_000003.pt")
    with open(os.path.join(part, "checkpoints", "ckpt_000003.pt"), "rb") as src, open(ck3, "wb") as dst:
        dst.write(src.read())
    assert run_in_process(config, "--resume", ck3, "--iterations", "6", "--run-dir", mid) == 0
    assert same_weights(load(full, "last.pt"), load(mid, "last.pt"))


BAD_SCHEDULES = [
    ([{"name": "a", "until": 2, "new_env": False, "set": [], "iters": 3}],
     "schedules.tiny[0]: unknown or missing stage keys ['iters']"),
    ([{"name": "a", "until": 4, "new_env": False, "set": []}, {"name": "b", "until": 4, "new_env": False, "set": []}],
     "schedules.tiny[1] (b): until must be an integer iteration above the previous stage's 4, got 4"),
    ([{"name": "a", "until": 2, "new_env": False, "set": ["algorithm.no_such_key=1"]}],
     "schedules.tiny[0] (a): unknown config key 'algorithm.no_such_key'"),
    ([{"name": "a", "until": 2, "new_env": False, "set": []},
      {"name": "b", "until": 4, "new_env": False, "set": ["runner.num_envs=32"]}],
     "schedules.tiny[1] (b): 'runner.num_envs' can only be set in the first stage"),
    ([{"name": "a", "until": 2, "new_env": False, "set": []},
      {"name": "b", "until": 4, "new_env": False, "set": ["env.terrain.mode=stairs"]}],
     "schedules.tiny[1] (b) changes env.terrain: the robots cannot carry over to another terrain, set new_env: true"),
    ([{"name": "a b", "until": 2, "new_env": False, "set": []}],
     "schedules.tiny[0] (a b): name must be a unique word"),
    ([], "schedules.tiny must be a non-empty list of stages"),
    ([{"name": "a", "until": 2, "new_env": False, "set": ["policy.standup_actor_tilt=0.6"]},
      {"name": "b", "until": 4, "new_env": False, "set": ["policy.standup_actor_tilt=0.5"]}],
     "schedules.tiny[1] (b) sets policy.standup_actor_tilt=0.5 after 0.6: a later stage may add the stand-up actor, "
     "not change or drop it"),
]


def test_a_later_stage_adds_the_standup_actor_as_a_copy_of_the_actor_and_a_resume_across_it_is_exact(tmp_path):
    """Stage b adds the stand-up actor (policy.standup_actor_tilt, not in the paper). With α_ppo = 0 nothing moves
    the actors, so at the end it is still stage a's actor; with training on, a run stopped at a's end and resumed
    from stage_a.pt into b ends with the weights of the uninterrupted run."""
    add = [{"name": "a", "until": 2, "new_env": False, "set": ["env.terrain.mode=flat"]},
           {"name": "b", "until": 4, "new_env": False, "set": ["policy.standup_actor_tilt=0.6"]}]
    config = write_config(tmp_path, add)
    still = str(tmp_path / "still")
    assert run_in_process(config, "--set", "algorithm.lr_ppo=0.0", "--set", "algorithm.desired_kl=null",
                          "--run-dir", still) == 0
    a, end = load(still, "stage_a.pt"), load(still, "last.pt")
    assert "standup_actor" not in a["model"] and end["config"]["policy"]["standup_actor_tilt"] == 0.6
    assert all(torch.equal(end["model"]["standup_actor"][k], a["model"]["actor"][k]) for k in a["model"]["actor"])
    full, part = str(tmp_path / "full"), str(tmp_path / "part")
    assert run_in_process(config, "--run-dir", full) == 0
    assert run_in_process(config, "--iterations", "2", "--run-dir", part) == 0
    assert run_in_process(config, "--resume", os.path.join(part, "checkpoints", "stage_a.pt"), "--iterations", "4",
                          "--run-dir", part) == 0
    f, p, fa = load(full, "last.pt"), load(part, "last.pt"), load(full, "stage_a.pt")
    assert same_weights(f, p)       # and its σ trained in b (the entropy bonus counts it)
    assert not torch.equal(f["model"]["standup_actor"]["log_std"], fa["model"]["actor"]["log_std"])


@pytest.mark.parametrize("stages,message", BAD_SCHEDULES)
def test_malformed_schedule_is_one_line_before_any_work(tmp_path, capsys, stages, message):
    config, d = write_config(tmp_path, stages), str(tmp_path / "run")
    code = train.main(["--config", config, "--schedule", "tiny", "--no-progress", "--run-dir", d])
    err = capsys.readouterr().err.strip()
    assert code == 2 and len(err.splitlines()) == 1 and err.startswith("error: ") and message in err, err
    assert not os.path.exists(d)                                 # nothing written


def test_unknown_schedule_in_a_subprocess_is_one_line(tmp_path):
    proc = run(write_config(tmp_path), "--run-dir", str(tmp_path / "r"), schedule="nope")
    assert proc.returncode == 2 and proc.stderr.strip().splitlines() == [
        "error: unknown schedule 'nope' (schedules in config.yaml: ['flat', 'paper', 'stairs', 'stairs-hop', 'tiny'])"]


def test_shipped_schedules_resolve_and_stage_lookup():
    cfg = train.resolve_config(train.parse_args([]))             # the default command's first stage
    assert cfg["runner"]["schedule"] == "stairs" and cfg["env"]["terrain"]["mode"] == "curriculum"
    stages, configs, total = train.resolve_schedule(*train.resolve_base(train.parse_args([])))
    assert total == stages[-1]["until"] == 2650
    assert configs[1]["env"]["terrain"]["mode"] == "stairs" and configs[1]["algorithm"]["hop_mix"] == 1.0
    # every method runs through the same stages (--method cts: the same boundaries, CTS's variant)
    cts_stages, cts_configs, _ = train.resolve_schedule(*train.resolve_base(train.parse_args(["--method", "cts"])))
    assert cts_stages == stages and all(c["algorithm"]["method"] == "cts" for c in cts_configs)
    # a --set wins over a stage's own value in every stage
    _, mine, _ = train.resolve_schedule(*train.resolve_base(train.parse_args(["--set", "algorithm.hop_mix=0.5"])))
    assert [c["algorithm"]["hop_mix"] for c in mine] == [0.5] * 5
    paper = train.resolve_config(train.parse_args(["--schedule", "paper"]))
    assert paper["algorithm"]["hop_mix"] == 0.0 and paper["env"]["rewards"]["scales"]["stairs_climb"] == 0.0
    assert [schedule.stage_index(stages, i) for i in (0, 1, 400, 401, 2300, 2301, 5000)] == [0, 0, 0, 1, 3, 4, 4]
    # every robot on the lanes from `ride` to `climb` (no flat field), then 6 field columns in `field`; β_mix 1 to 1200,
    # then annealed to 0 at 1500 under the gate, set from `anneal` on
    assert [(s["name"], s["until"], s["new_env"]) for s in stages] == [
        ("walk", 400, False), ("ride", 1200, True), ("anneal", 1700, False), ("climb", 2300, False),
        ("field", 2650, True)]
    assert [c["env"]["terrain"]["stairs"]["flat_field_columns"] for c in configs] == [0, 0, 0, 0, 6]
    assert [(c["algorithm"]["hop_mix_iterations"], c["algorithm"]["hop_mix_gate"]) for c in configs[1:]] == \
        [([1200, 1500], 0.0)] + [([1200, 1500], 0.9)] * 3


def _leaves(d: dict, prefix: str = "") -> dict:
    out = {}
    for k, v in d.items():
        out.update(_leaves(v, f"{prefix}{k}.") if isinstance(v, dict) else {prefix + k: v})
    return out


def _shipped_against_stage(shipped: str, stage_cfg: dict) -> tuple:
    """(checkpoint, its config's leaves, the keys where they differ from stage_cfg's, schedules.* aside)."""
    ckpt = torch.load(os.path.join(ROOT, "checkpoints", shipped), map_location="cpu", weights_only=False)
    mine, theirs = _leaves(stage_cfg), _leaves(C.upgrade_config(ckpt["config"])[0])
    differ = {k for k in set(mine) | set(theirs) if not k.startswith("schedules.") and mine.get(k) != theirs.get(k)}
    return ckpt, theirs, differ


@pytest.mark.parametrize("stage,shipped", [("climb", "dynawm-hop.pt"), ("field", "dynawm-hop-field.pt")])
def test_stairs_hop_declares_the_hand_staged_runs_of_the_shipped_checkpoints(stage, shipped):
    """The schedule is the recipe the shipped hop checkpoints were trained with by hand (--resume --new-env --set
    per stage): its stage's config equals the one each file carries in every key but the run's own (the seed,
    the threads, the iteration count and the schedule name)."""
    stages, configs, total = train.resolve_schedule(*train.resolve_base(train.parse_args(["--schedule", "stairs-hop"])))
    assert [(s["name"], s["until"], s["new_env"]) for s in stages] == [
        ("walk", 600, False), ("mix", 1100, True), ("practice", 1350, True), ("anneal", 1850, False),
        ("climb", 3100, False), ("field", 3700, True)] and total == 3700
    ckpt, theirs, differ = _shipped_against_stage(shipped, configs[[s["name"] for s in stages].index(stage)])
    assert ckpt["iteration"] == next(s["until"] for s in stages if s["name"] == stage)
    run_keys = {"runner.seed", "runner.torch_threads", "env.sim.nthread", "runner.iterations", "runner.schedule",
                "runner.check_interval"}      # the in-training check only logs; it came after these runs
    assert differ == run_keys, sorted(differ)
    assert theirs["runner.seed"] == 3


@pytest.mark.parametrize("shipped,argv,method,run_keys", [
    # made while `stairs` was `stairs-lanes`; the in-training check (it only logs) came after both runs
    ("dynawm.pt", ["--wm", "res", "--mt", "on"], "dynawm", {"runner.schedule", "runner.check_interval"}),
    ("cts.pt", ["--method", "cts"], "cts", {"runner.check_interval"})])
def test_the_default_schedule_declares_the_shipped_policies(shipped, argv, method, run_keys):
    """checkpoints/dynawm.pt and cts.pt are `python train.py ARGV` to its end: each one's config equals the last
    stage's in every key but run_keys."""
    stages, configs, _ = train.resolve_schedule(*train.resolve_base(train.parse_args(argv)))
    ckpt, theirs, differ = _shipped_against_stage(shipped, configs[-1])
    assert ckpt["iteration"] == stages[-1]["until"] and ckpt["stage"] == stages[-1]["name"]
    assert differ == run_keys, sorted(differ)
    assert theirs["runner.seed"] == 0 and theirs["algorithm.method"] == method


@pytest.mark.parametrize("shipped", sorted(f for f in os.listdir(os.path.join(ROOT, "checkpoints")) if f.endswith(".pt")))
def test_every_shipped_checkpoint_resolves_its_schedule_for_a_resume(shipped):
    """`train.py --resume checkpoints/X.pt --new-env` builds on a shipped policy: the config and schedule the file
    carries pass today's checks, and the resumed run's stage is the one the file ends in."""
    path = os.path.join(ROOT, "checkpoints", shipped)
    ckpt = torch.load(path, map_location="cpu", weights_only=False)
    args = train.parse_args(["--resume", path, "--new-env"])
    stages, _, total = train.resolve_schedule(*train.resolve_base(args, ckpt))
    k = schedule.stage_index(stages, ckpt["iteration"])
    assert total >= ckpt["iteration"]
    if "stage" in ckpt:
        assert stages[k]["name"] == ckpt["stage"]
