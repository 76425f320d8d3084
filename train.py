"""Train DynaWM or one of its baselines (paper §IV-B) on the MuJoCo wheel-legged env.

    python train.py --wm res --mt on                 # DynaWM through the default schedule (stairs)
    python train.py --method cts                     # CTS baseline (world model off, direct MSE), same schedule
    python train.py --schedule paper                 # the paper's setup alone (curriculum, Table III, no aids)
    python train.py --wm mlp --mt off --set runner.num_envs=256 --iterations 100
    python train.py --profile paper                  # the paper's 4000 envs (3000/1000) and CTS network sizes
    python train.py --resume runs/X/checkpoints/last.pt --run-dir runs/X   # continue in place

Every hyperparameter lives in config.yaml; `--set key=value` overrides any of them (unknown keys are errors).
A run follows a schedule of config.yaml's `schedules:` (schedule.py): stages with their own overrides, run in
this one process and run folder, with checkpoints/stage_<name>.pt at the end of each.
A run folder runs/<YYYYmmdd-HHMMSS>-<variant>/ holds config.yaml (resolved), metrics.csv, curves.png and
checkpoints/ (last.pt, periodic ckpt_<it>.pt, and a slim final.pt at the end; evaluate.py --export writes
the deployable TorchScript policy.pt).
"""
import argparse
import csv
import datetime
import os
import shutil
import signal
import sys
import time

import numpy as np
import torch
import yaml

import checkpoint
import checks
import dynawm
import schedule
from config import ConfigError, apply_overrides, check_output_dir, load_config, upgrade_config
from env import WheelLeggedEnv
from metrics import pc_correlation
from stair_aids import HopMixAnneal, hop_mix_weight
from standup_ref import StandupReference

# --method implies these (§IV-B): CTS has neither world model nor momentum target; rma and robust have no student.
METHOD_IMPLIES = {"dynawm": {}, "cts": {"wm": "off", "mt": "off"}, "rma": {"wm": "off", "mt": "off"},
                  "robust": {"wm": "off", "mt": "off"}}
BASE_COLUMNS = ["iteration", "stage", "total_steps", "wall_s", "collect_s", "update_s", "steps_per_s", "episodes",
                "ep_return", "ep_length_s", "terrain_level", "num_unstable"]


def parse_args(argv):
    try:                                    # the schedules' stages, for --help
        cfg = load_config(None)
        plans = "; ".join(f"{name}{' (default)' if name == cfg['runner']['schedule'] else ''}: "
                          + ", ".join(f"{st['name']} to {st['until']}" for st in stages)
                          for name, stages in cfg["schedules"].items())
    except (ConfigError, KeyError, TypeError):
        plans = "see config.yaml"
    p = argparse.ArgumentParser(description="Train DynaWM (Algorithm 1) or a §IV-B baseline through a schedule of "
                                            "config.yaml.",
                                epilog=f"Schedules, iterations: {plans}. Wall times on 2 cores: README.md, \"Train\". "
                                       "Example: python train.py --wm res --mt on")
    p.add_argument("--config", default="config.yaml", help="YAML config (default: config.yaml)")
    p.add_argument("--schedule", help="stage list from schedules in config.yaml: stairs (default), paper, flat")
    p.add_argument("--profile", help="named override list from runner.profiles in config.yaml, e.g. paper")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                   help="override a config value, e.g. --set algorithm.tau=0.95 (repeatable)")
    p.add_argument("--method", choices=dynawm.METHODS, help="dynawm (default) | cts | rma | robust")
    p.add_argument("--wm", choices=("res", "resnet", "mlp", "off"), help="world model (dynawm only)")
    p.add_argument("--mt", choices=("on", "off"), help="momentum target encoder (dynawm only)")
    p.add_argument("--iterations", type=int,
                   help="total iterations (runner.iterations; default: the end of the schedule)")
    p.add_argument("--max-minutes", type=float, metavar="MIN",
                   help="stop and save after this much training wall time, summed over resumes (runner.max_wall_min)")
    p.add_argument("--num-envs", type=int, help="robots (runner.num_envs)")
    p.add_argument("--seed", type=int, help="runner.seed")
    p.add_argument("--device", help="cpu | cuda | auto (runner.device)")
    p.add_argument("--run-dir", help="run folder (default: runs/<YYYYmmdd-HHMMSS>-<variant>)")
    p.add_argument("--resume", metavar="CKPT", help="continue from a full checkpoint (a slim one: with --new-env only, "
                                                "fresh optimizers)")
    p.add_argument("--new-env", action="store_true",
                   help="with --resume: continue networks, optimizers and iteration count on a freshly built and "
                        "reset environment (e.g. after --set env.terrain...), instead of restoring its state")
    p.add_argument("--new-student", action="store_true",
                   help="with --resume --new-env: keep teacher encoder, actor, critic and world model, and train the "
                        "student encoder, its momentum target and predictor from a fresh start (e.g. with --set "
                        "env.observation.history_len=10)")
    p.add_argument("--no-progress", action="store_true", help="no tqdm bar (logs still go to metrics.csv)")
    p.add_argument("--plot", nargs="+", metavar="RUN_DIR",
                   help="only plot: overlay the training curves of these run folders into --out (no training)")
    p.add_argument("--out", default="curves_compare.png", help="figure written by --plot (default: curves_compare.png)")
    return p.parse_args(argv)


def cli_overrides(args) -> list:
    """--method/--wm/--mt and the runner flags as "key=value" strings; a flag contradicting --method fails."""
    out = []
    if args.method:
        for flag, value in METHOD_IMPLIES[args.method].items():
            given = getattr(args, flag)
            if given is not None and given != value:
                raise ConfigError(f"--method {args.method} needs --{flag} {value}, got --{flag} {given}")
            setattr(args, flag, value)
        out.append(f"algorithm.method={args.method}")
    if args.wm:
        out.append(f"algorithm.world_model='{args.wm}'")          # quoted: YAML reads a bare off as false
    if args.mt:
        out.append(f"algorithm.momentum_target={'true' if args.mt == 'on' else 'false'}")
    if args.max_minutes is not None:                     # fixed-point: YAML reads 1e-05 as a string
        out.append(f"runner.max_wall_min={args.max_minutes:.12f}")
    for flag, key in (("schedule", "runner.schedule"), ("iterations", "runner.iterations"),
                      ("num_envs", "runner.num_envs"), ("seed", "runner.seed"), ("device", "runner.device")):
        if getattr(args, flag) is not None:
            out.append(f"{key}={getattr(args, flag)}")
    return out


def resolve_base(args, ckpt=None) -> tuple:
    """(base, overrides): base = config.yaml (or the checkpoint's base config on --resume) <- profile <- --set
    <- flags, before any stage's overrides; `overrides` are the run's own (profile, --set, flags, and on
    --resume the training's before them), applied again on top of every stage's, so that they always win."""
    profile, earlier = [], []
    if ckpt is not None:
        cfg, filled = upgrade_config(ckpt.get("base_config", ckpt["config"]))
        if filled:
            print(f"note: {args.resume} predates config keys {filled}; using the values that reproduce its "
                  "training (config.LEGACY_VALUES)", file=sys.stderr)
        earlier = list(ckpt.get("overrides", []))
    else:
        cfg = load_config(args.config)
    if args.profile:
        profiles = cfg["runner"]["profiles"]
        if args.profile not in profiles:
            raise ConfigError(f"unknown profile '{args.profile}' (runner.profiles has {sorted(profiles)})")
        profile = profiles[args.profile]
    mine = [*profile, *args.set, *cli_overrides(args)]
    return apply_overrides(cfg, mine), [*earlier, *mine]


def check_stage_config(cfg: dict) -> None:
    """One-line ConfigError (or ValueError) for a stage config that would fail later, before any work."""
    dynawm.resolve_variant(cfg["algorithm"])            # names the inconsistent key
    hop_mix_weight(cfg["algorithm"], 0)                 # ... and a bad reference-hop mix schedule
    hop_mix_weight(cfg["algorithm"], 0, "standup_mix")  # ... or reference stand-up's, and its motions' file
    if cfg["algorithm"]["standup_mix"] or cfg["algorithm"]["standup_bc_coef"]:
        StandupReference(cfg["algorithm"]["standup_ref"], cfg["env"]["init"]["fallen_states"])
    limit = cfg["runner"]["max_wall_min"]
    if limit is not None and (isinstance(limit, bool) or not isinstance(limit, (int, float)) or limit <= 0):
        raise ConfigError(f"runner.max_wall_min must be a positive number of minutes or null, got {limit!r}")


def resolve_schedule(base: dict, overrides: list) -> tuple:
    """(stages, the config of each stage, total iterations), every stage checked before any work."""
    stages = schedule.stages_of(base)
    configs = [schedule.stage_config(base, stages, k, overrides) for k in range(len(stages))]
    for k, cfg in enumerate(configs):
        check_stage_config(cfg)
        if k and not stages[k]["new_env"] and cfg["env"]["terrain"] != configs[k - 1]["env"]["terrain"]:
            raise ConfigError(f"schedules.{base['runner']['schedule']}[{k}] ({stages[k]['name']}) changes "
                              "env.terrain: the robots cannot carry over to another terrain, set new_env: true")
        before, tilt = configs[k - 1]["policy"]["standup_actor_tilt"], cfg["policy"]["standup_actor_tilt"]
        if k and before > 0 and tilt != before:
            raise ConfigError(f"schedules.{base['runner']['schedule']}[{k}] ({stages[k]['name']}) sets "
                              f"policy.standup_actor_tilt={tilt!r} after {before!r}: a later stage may add the "
                              "stand-up actor, not change or drop it")
    return stages, configs, schedule.total_iterations(configs[-1], stages)


def resolve_config(args, ckpt=None) -> dict:
    """The config the run starts with: its schedule's stage at iteration 0 (or at the checkpoint's iteration)."""
    stages, configs, _ = resolve_schedule(*resolve_base(args, ckpt))
    return configs[schedule.stage_index(stages, ckpt["iteration"] if ckpt else 0)]


class EpisodeStats:
    """Per-robot episode return/length bookkeeping and per-iteration means of the env's episode info;
    `is_student` (bool per robot, CTS) also gives the student group's own mean return."""

    def __init__(self, num_envs: int, is_student=None):
        self.ret = np.zeros(num_envs)
        self.is_student = np.zeros(num_envs, bool) if is_student is None else np.asarray(is_student, bool)
        self.reset_iteration()

    def reset_iteration(self):
        self.ep_returns, self.ep_info, self.unstable, self.terrain_level = [], [], 0, float("nan")
        self.ep_returns_student = []

    def on_step(self, obs, reward, done, info):
        self.ret += reward
        if done.any():
            finished = self.ret[done]
            self.ep_returns.extend(finished.tolist())
            self.ep_returns_student.extend(self.ret[done & self.is_student].tolist())
            self.ret[done] = 0.0
        if info["episode"]:
            self.ep_info.append(info["episode"])
        self.unstable += int(info["num_unstable"])
        self.terrain_level = float(info["terrain_level"])

    def row(self, level_by_type: dict) -> dict:
        """Means over the episodes that ended in this iteration (blank when none ended); `level_by_type`
        is the env's terrain_level_by_type() at the iteration's end."""
        out = {"episodes": len(self.ep_returns), "num_unstable": self.unstable, "terrain_level": self.terrain_level,
               "ep_return": np.mean(self.ep_returns) if self.ep_returns else ""}
        if self.is_student.any():      # the deployed policy's group (students act on E_θˢ)
            out["ep_return_student"] = np.mean(self.ep_returns_student) if self.ep_returns_student else ""
        if len(level_by_type) > 1:     # curriculum: the level on each terrain type
            out.update({f"terrain_level_{k}": v for k, v in level_by_type.items()})
        keys = {k for d in self.ep_info for k in d if k != "terrain_level"}
        for k in keys:
            out["ep_length_s" if k == "length_s" else k] = float(np.mean([d[k] for d in self.ep_info if k in d]))
        return out


def pc_correlation_hook(agent, buf, max_samples: int) -> dict:
    """Student/teacher PC-correlation with terrain height on this rollout (metrics.pc_correlation)."""
    labels = buf.terrain_label.reshape(-1)
    rows = np.arange(0, labels.size, max(1, labels.size // max_samples))[:max_samples]  # strided: no RNG use
    idx = torch.as_tensor(rows, device=buf.obs.device)
    out = {}
    with torch.no_grad():
        if agent.teacher_encoder is not None:
            z = agent.teacher_encoder(buf.priv.flatten(0, 1)[idx])
            out["pc_corr_teacher"] = float(pc_correlation(z.cpu().numpy(), labels[rows]))
        if agent.student_encoder is not None:
            z = agent.student_encoder(buf.hist.flatten(0, 1)[idx])
            out["pc_corr_student"] = float(pc_correlation(z.cpu().numpy(), labels[rows]))
    return out


def plot_curves(metrics_paths, out_path: str, labels=None) -> None:
    """curves.png as the paper's training-curves figure: prediction loss, episode reward, terrain level
    (mean, and dashed the stairs-up tiles'), PC-correlation (teacher solid, student dashed); the student
    group's episode reward is dashed beside the mean; (e) the in-training check (checks.py), teacher solid and
    student dashed, the top of 12 and 16 cm box stairs (mean over its two treads).

    `metrics_paths`: one metrics.csv, or several runs to overlay (one colour each, named by `labels`).
    """
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    paths = [metrics_paths] if isinstance(metrics_paths, str) else list(metrics_paths)
    labels = labels or [os.path.basename(os.path.dirname(os.path.abspath(p))) for p in paths]
    runs = []
    for p in paths:
        with open(p) as f:
            runs.append(list(csv.DictReader(f)))
    if not any(runs):
        return

    def series(rows, key):
        pts = [(int(r["iteration"]), float(r[key])) for r in rows if r.get(key) not in (None, "")]
        pts = [p for p in pts if np.isfinite(p[1])]      # PC-corr is nan where every label is equal (flat)
        return [p[0] for p in pts], [p[1] for p in pts]

    for rows in runs:      # the in-training check (checks.py): reach-the-top rate per riser, mean over its treads
        for r in rows:
            for key in [k for k in r if k.startswith("check_") and k.count("cm_") == 1]:
                name = key.rsplit("_", 1)[0]                # check_<policy>_<riser>cm
                cells = [r[k] for k in r if k.startswith(name + "_") and r[k] not in (None, "")]
                if cells:
                    r[name] = np.mean([float(v) for v in cells])

    from matplotlib.ticker import MaxNLocator
    fig, axes = plt.subplots(1, 5, figsize=(22, 3.8))
    panels = [("(a) prediction loss L_pred", "L_pred (eq. 5)", [("loss_pred", "-")]),
              ("(b) episode reward", "episode return", [("ep_return", "-"), ("ep_return_student", "--")]),
              ("(c) terrain level", "curriculum level", [("terrain_level", "-"), ("terrain_level_stairs_up", "--")]),
              ("(d) PC-correlation (height)", "PC-Corr", [("pc_corr_teacher", "-"), ("pc_corr_student", "--")]),
              ("(e) check: top of box stairs, stand-up", "success (%)",
               [(f"check_{p}_{h}", s) for p, s in (("teacher", "-"), ("student", "--"))
                for h in ("12cm", "16cm", "standup")])]
    # stage boundaries of a scheduled run (metrics.csv's stage column; the first run's, when overlaid)
    bounds = [(int(a["iteration"]), b["stage"]) for a, b in zip(runs[0], runs[0][1:])
              if a.get("stage") and b.get("stage") and a["stage"] != b["stage"]]
    for ax, (title, ylabel, keys) in zip(axes, panels):
        for k, (rows, label) in enumerate(zip(runs, labels)):
            for key, style in keys:
                x, y = series(rows, key)
                if x:
                    name = key if len(runs) == 1 else f"{label}: {key}"
                    ax.plot(x, y, style, color=f"C{k}" if len(runs) > 1 else None, label=name,
                            marker="." if len(x) < 30 else None)
        ax.set_title(title)
        ax.set_xlabel("iteration")
        ax.set_ylabel(ylabel)
        ax.xaxis.set_major_locator(MaxNLocator(integer=True))
        if keys[0][0] == "loss_pred" and ax.lines:
            ax.set_yscale("log")
        if (len(keys) > 1 or len(runs) > 1) and ax.lines:
            ax.legend(fontsize=7)
        if not ax.lines:
            ax.text(0.5, 0.5, "no data yet", ha="center", va="center", transform=ax.transAxes)
        for x, name in bounds:          # the stage that starts after iteration x
            ax.axvline(x, color="0.6", lw=0.8, ls=":")
            ax.text(x, 1.0, f" {name}", transform=ax.get_xaxis_transform(), fontsize=7, color="0.4",
                    rotation=90, va="top", ha="left")
    fig.tight_layout()
    fig.savefig(out_path, dpi=90)
    plt.close(fig)


def claim_fresh_dir(path: str) -> str:
    """Create and return `path`, or `path`-2, -3, ... where it exists: os.makedirs fails on an existing folder, so
    two processes never get the same one."""
    for i in range(1, 1000):
        candidate = path if i == 1 else f"{path}-{i}"
        try:
            os.makedirs(candidate)
            return candidate
        except FileExistsError:
            pass
    raise ConfigError(f"runner.run_root: no free run folder next to {path}")


class MetricsLog:
    """metrics.csv, one row per iteration. A new column (e.g. the first loss row) rewrites the file with the
    wider header; a resumed run keeps the rows up to the resumed iteration and drops later ones."""

    def __init__(self, path: str, fields: list, start_iteration: int):
        self.path, self.fields = path, list(fields)
        rows = []
        if start_iteration > 0 and os.path.isfile(path):
            with open(path) as f:
                reader = csv.DictReader(f)
                self.fields += [k for k in reader.fieldnames if k not in self.fields]
                rows = [r for r in reader if int(r["iteration"]) <= start_iteration]
        self._rewrite(rows)

    def _rewrite(self, rows: list) -> None:
        with open(self.path, "w", newline="") as f:
            w = csv.DictWriter(f, self.fields, restval="")
            w.writeheader()
            w.writerows(rows)

    def write(self, row: dict) -> None:
        new = [k for k in row if k not in self.fields]
        if new:
            with open(self.path) as f:
                rows = list(csv.DictReader(f))
            self.fields += sorted(new)
            self._rewrite(rows)
        with open(self.path, "a", newline="") as f:
            csv.DictWriter(f, self.fields, restval="").writerow(row)


def rng_state() -> dict:
    state = {"torch": torch.get_rng_state(), "numpy": checkpoint.to_saveable(np.random.get_state(legacy=False))}
    if torch.cuda.is_available():
        state["cuda"] = torch.cuda.get_rng_state_all()
    return state


def set_rng_state(state: dict) -> None:
    torch.set_rng_state(state["torch"])
    np.random.set_state(checkpoint.from_saveable(state["numpy"]))
    if "cuda" in state and torch.cuda.is_available():
        torch.cuda.set_rng_state_all(state["cuda"])


# what the networks' shapes follow: a resume may not change these (--new-student: but the student's)
NETWORK_KEYS = ("policy.", "algorithm.method", "algorithm.world_model", "algorithm.momentum_target",
                "algorithm.world_model_sees_action", "env.observation.")
STUDENT_KEYS = ("policy.student_encoder", "policy.predictor", "env.observation.history_len")


def flat_items(cfg: dict, prefix: str = ""):
    """(dotted key, value) of every leaf of a config."""
    for k, v in cfg.items():
        if isinstance(v, dict):
            yield from flat_items(v, f"{prefix}{k}.")
        else:
            yield f"{prefix}{k}", v


def check_same_networks(old: dict, new: dict, new_student: bool) -> None:
    """One-line ConfigError naming the first key a resume changes that the networks' shapes follow."""
    mine = dict(flat_items(new))
    for key, value in flat_items(old):
        if key.startswith(NETWORK_KEYS) and not (new_student and key.startswith(STUDENT_KEYS)) \
                and key not in schedule.ADDABLE and key in mine and mine[key] != value:
            raise ConfigError(f"--resume: the checkpoint has {key}={value!r}, this run {mine[key]!r}; the networks "
                              "cannot change on resume" + (" (--new-env --new-student starts the student afresh)"
                                                           if key.startswith(STUDENT_KEYS) else ""))


def restore_optimizers(trainer, states: dict, old_alg: dict, skip=()) -> None:
    """Load the optimizer states of a checkpoint or of the previous stage into `trainer`. An optimizer the
    states lack starts afresh, as does the imitation step's when its networks changed (hop_bc_actor_only)."""
    bc_nets_changed = old_alg["hop_bc_actor_only"] != trainer.alg["hop_bc_actor_only"]
    for k, opt in trainer.optimizers.items():
        if k in skip or k not in states or (k == "hop_bc" and bc_nets_changed):
            continue
        opt.load_state_dict(states[k])


class Run:
    """Everything one training run holds: config, env, agent, trainer, run folder, logs."""

    def __init__(self, args):
        if args.new_env and not args.resume:
            raise ConfigError("--new-env needs --resume")
        if args.new_student and not args.new_env:   # a new history length cannot take the saved robot histories
            raise ConfigError("--new-student needs --resume and --new-env")
        ckpt = checkpoint.read_checkpoint(args.resume) if args.resume else None
        slim = ckpt is not None and "optimizer" not in ckpt
        if slim and not args.new_env:
            raise ConfigError(f"{args.resume} is a slim checkpoint (no optimizer, RNG or env state): it continues "
                              "only with --new-env, as a fine-tune with fresh optimizers")
        self.base, self.overrides = resolve_base(args, ckpt)
        self.stages, self.configs, self.total = resolve_schedule(self.base, self.overrides)
        self.k = schedule.stage_index(self.stages, ckpt["iteration"] if ckpt else 0)
        self.cfg = cfg = self.configs[self.k]
        run = cfg["runner"]
        if ckpt is not None:
            check_same_networks(upgrade_config(ckpt["config"])[0], cfg, args.new_student)
        self.dir = args.run_dir or os.path.join(run["run_root"], f"{datetime.datetime.now():%Y%m%d-%H%M%S}-"
                                                                 f"{dynawm.variant_name(cfg)}")
        check_output_dir(self.dir, "--run-dir")
        device = run["device"] if run["device"] != "auto" else ("cuda" if torch.cuda.is_available() else "cpu")
        if device.startswith("cuda") and not torch.cuda.is_available():
            raise ConfigError(f"runner.device={device} but CUDA is not available")
        if run["torch_threads"]:
            torch.set_num_threads(run["torch_threads"])
        torch.manual_seed(run["seed"])
        np.random.seed(run["seed"])
        self.env = env = WheelLeggedEnv(cfg["env"], run["num_envs"], seed=run["seed"])
        self.agent = dynawm.Agent(cfg, env.num_obs, env.num_privileged, env.history_len, env.num_actions).to(device)
        self.trainer = dynawm.DynaWM(self.agent, cfg, env.num_envs, device)
        self.variant, self.device = dynawm.variant_name(cfg), device
        self.stats = EpisodeStats(env.num_envs, self.trainer.is_student.cpu().numpy())
        self.start, self.wall_offset, self.t_start = 0, 0.0, time.time()
        self.anneal = HopMixAnneal()                    # β_mix's gated anneal (stair aids; idle in the paper)
        self.standup_anneal = HopMixAnneal("standup_mix")   # the reference stand-up's (idle in the paper)
        if ckpt is not None:
            checkpoint.check_layouts(ckpt, env)
            if args.new_student and not self.agent.has_student_group:
                raise ConfigError(f"--new-student: method {self.agent.method} has no distilled student")
            fresh = checkpoint.STUDENT_NETWORKS if args.new_student else ()
            # not in the paper: a stand-up actor the checkpoint lacks starts as a copy of its actor
            add_standup = self.agent.standup_actor is not None and "standup_actor" not in ckpt["model"]
            checkpoint.load_networks(self.agent, ckpt, skip=fresh + (("standup_actor",) if add_standup else ()))
            if add_standup:                             # in place: the trainer's optimizers hold its parameters
                self.agent.standup_actor.load_state_dict(self.agent.actor.state_dict())
            if not slim:                                # a slim one fine-tunes: fresh Adam moments, the seed's RNG
                # Adam moments of the old θˢ, ξ do not fit new ones, nor the old PPO step's a new stand-up actor
                skip = (("student",) if args.new_student else ()) + (("ppo", "hop_bc") if add_standup else ())
                restore_optimizers(self.trainer, ckpt["optimizer"], upgrade_config(ckpt["config"])[0]["algorithm"],
                                   skip=skip)
                set_rng_state(ckpt["rng"])
            self.start = ckpt["iteration"]
            self.wall_offset = float(ckpt.get("wall_s", 0.0))   # metrics.csv's wall_s continues across resumes
            if "hop_mix_anneal" in ckpt:                # older checkpoints annealed linearly: nothing held
                self.anneal.load_state_dict(ckpt["hop_mix_anneal"])
            if "standup_mix_anneal" in ckpt:
                self.standup_anneal.load_state_dict(ckpt["standup_mix_anneal"])
            if args.new_env:
                self.obs = env.reset()
            else:
                env_state = checkpoint.from_saveable(ckpt["env_state"])
                try:
                    env.load_state_dict(env_state["env"])
                except ValueError as e:
                    raise ValueError(f"{args.resume}: {e}; --new-env continues its networks on a fresh environment") from None
                self.stats.ret[:] = env_state["episode_return"]
                self.obs = env.get_observations()
        else:
            self.obs = env.reset()
        if args.run_dir:
            self.created_dir = not os.path.exists(self.dir)   # a run that fails before its first iteration removes it
        else:                                           # two runs started in the same second get two folders
            self.dir, self.created_dir = claim_fresh_dir(self.dir), True
        self.ckpt_dir = os.path.join(self.dir, "checkpoints")
        os.makedirs(self.ckpt_dir, exist_ok=True)
        with open(os.path.join(self.dir, "config.yaml"), "w") as f:   # --config of this file reruns the run
            yaml.safe_dump(self.base, f, sort_keys=False)
        self.metrics_path = os.path.join(self.dir, "metrics.csv")
        fields = [*BASE_COLUMNS, *(f"rew_{t}" for t in env.reward_terms), "pc_corr_teacher", "pc_corr_student"]
        self.log = MetricsLog(self.metrics_path, fields, self.start)

    def wall_s(self) -> float:
        """Training wall time in s, summed over the processes of this run (its resumes)."""
        return round(self.wall_offset + time.time() - self.t_start, 2)

    def save(self, iteration: int, periodic: bool) -> dict:
        """Full checkpoint to checkpoints/last.pt (and ckpt_<it>.pt when periodic, stage_<name>.pt at the end
        of a stage), atomically."""
        ck = checkpoint.make_checkpoint(self.cfg, self.agent, iteration, self.env.obs_layout,
                                        self.env.privileged_layout, self.env.num_actions, trainer=self.trainer,
                                        rng=rng_state(),
                                        env_state={"env": self.env.state_dict(), "episode_return": self.stats.ret})
        ck.update(wall_s=self.wall_s(), base_config=self.base, overrides=self.overrides,
                  stage=self.stages[self.k]["name"], hop_mix_anneal=self.anneal.state_dict(),
                  standup_mix_anneal=self.standup_anneal.state_dict())
        last = os.path.join(self.ckpt_dir, "last.pt")
        checkpoint.save_checkpoint(last, ck)
        if periodic:
            shutil.copyfile(last, os.path.join(self.ckpt_dir, f"ckpt_{iteration:06d}.pt"))
        if iteration == self.stages[self.k]["until"]:
            shutil.copyfile(last, os.path.join(self.ckpt_dir, f"stage_{self.stages[self.k]['name']}.pt"))
        return ck

    def enter_stage(self, k: int) -> None:
        """Switch to stage k at its first iteration: its config, the env rebuilt from it (robots reset where the
        stage says new_env, carried over otherwise), and a trainer for it with the optimizers' state kept."""
        old_env, old_alg, st = self.env, self.cfg["algorithm"], self.stages[k]
        self.k, self.cfg = k, self.configs[k]
        env = WheelLeggedEnv(self.cfg["env"], old_env.num_envs, seed=self.cfg["runner"]["seed"])
        if st["new_env"]:
            self.obs = env.reset()
            self.stats.ret[:] = 0.0
        else:
            env.load_state_dict(old_env.state_dict())
            self.obs = env.get_observations()
        states = {name: opt.state_dict() for name, opt in self.trainer.optimizers.items()}
        tilt = self.cfg["policy"]["standup_actor_tilt"]
        add_standup = tilt > 0 and self.agent.standup_actor is None     # not in the paper: the stand-up actor
        if add_standup:
            self.agent.add_standup_actor(tilt)
        self.trainer = dynawm.DynaWM(self.agent, self.cfg, env.num_envs, self.device)
        # the PPO step's Adam moments do not fit its new parameter list (as on a resume that adds it)
        restore_optimizers(self.trainer, states, old_alg, skip=("ppo", "hop_bc") if add_standup else ())
        self.env = env
        del old_env

    def train(self, progress: bool) -> int:
        """Iterations start+1 .. runner.iterations; returns the process exit code."""
        run, stats = self.cfg["runner"], self.stats
        last = os.path.join(self.ckpt_dir, "last.pt")
        stop = {"requested": 0}                         # the signal number once one came

        def on_sigint(signum, frame):
            if stop["requested"]:                       # second Ctrl-C: leave now, the last checkpoint stays
                raise KeyboardInterrupt
            stop["requested"] = signum
            print(f"\n{signal.Signals(signum).name}: finishing this iteration, then saving "
                  "(Ctrl-C again: quit without saving)", file=sys.stderr)

        # SIGTERM (a scheduler's or `timeout`'s stop) is treated like a first Ctrl-C
        old_handlers = {sig: signal.signal(sig, on_sigint) for sig in (signal.SIGINT, signal.SIGTERM)}
        total, bar, buf, self.t_start = self.total, None, None, time.time()
        final = os.path.join(self.ckpt_dir, "final.pt")
        limit_s = None if run["max_wall_min"] is None else 60.0 * run["max_wall_min"]
        if progress:
            from tqdm import tqdm
            bar = tqdm(total=total, initial=self.start, unit="it", dynamic_ncols=True)   # ETA: the whole schedule
        plan = ", ".join(f"{st['name']} to {min(st['until'], total)}" for st in self.stages[:schedule.stage_index(
            self.stages, total) + 1])
        print(f"run folder: {self.dir}  ({self.variant}, {self.env.num_envs} robots, {self.device}; "
              f"schedule {run['schedule'] or '-'}: {plan})", file=sys.stderr)
        done = self.start                               # the last iteration logged
        try:
            if limit_s is not None and self.wall_s() >= limit_s:
                print(f"time limit: the checkpoint has {self.wall_s():.0f} s of training >= runner.max_wall_min "
                      f"{run['max_wall_min']}; nothing to do (raise --max-minutes to continue)", file=sys.stderr)
                return 0
            for it in range(self.start + 1, total + 1):
                if schedule.stage_index(self.stages, it) != self.k:
                    self.enter_stage(schedule.stage_index(self.stages, it))
                    buf = None
                cfg, env, stage = self.cfg, self.env, self.stages[self.k]["name"]
                if bar is not None:
                    bar.set_description(f"{self.variant} {stage}")
                stats.reset_iteration()
                t0 = time.perf_counter()
                mix = self.anneal.weight(cfg["algorithm"], it)
                standup_mix = self.standup_anneal.weight(cfg["algorithm"], it)
                buf, self.obs = self.trainer.collect(env, self.obs, buf, on_step=stats.on_step, mix=mix,
                                                     standup_mix=standup_mix)
                t1 = time.perf_counter()
                try:
                    losses = self.trainer.update(buf)
                except dynawm.NonFiniteLoss as e:
                    kept = f"the last good checkpoint stays: {last}" if os.path.isfile(last) else \
                        "no checkpoint was written before it"
                    print(f"error: {e} at iteration {it}; stopping, {kept}", file=sys.stderr)
                    return 1
                t2 = time.perf_counter()
                steps = env.num_envs * cfg["algorithm"]["num_steps"]
                row = {"iteration": it, "stage": stage, "total_steps": it * steps, "wall_s": self.wall_s(),
                       "collect_s": round(t1 - t0, 4), "update_s": round(t2 - t1, 4),
                       "steps_per_s": round(steps / (t2 - t0), 1), **stats.row(env.terrain_level_by_type()), **losses}
                if cfg["algorithm"]["hop_mix"]:
                    row["hop_mix"] = mix
                if cfg["algorithm"]["standup_mix"]:
                    row["standup_mix"] = standup_mix
                self.anneal.observe(row.get("stairs_climbed"))
                self.standup_anneal.observe(row.get("fallen_stood_up"))
                if run["pc_corr_interval"] and it % run["pc_corr_interval"] == 0:
                    row.update(pc_correlation_hook(self.agent, buf, run["pc_corr_samples"]))
                if run["check_interval"] and it % run["check_interval"] == 0:
                    t3 = time.perf_counter()
                    row.update(checks.training_check(self.agent, cfg["env"], {
                        "obs_layout": env.obs_layout, "privileged_layout": env.privileged_layout,
                        "num_actions": env.num_actions}))
                    row["check_s"] = round(time.perf_counter() - t3, 2)
                self.log.write(row)
                done = it
                if bar is not None:
                    bar.update(1)
                    # ep_return: metrics.csv's, the mean return of the episodes that ended in this iteration
                    post = {"ep_return": f"{row['ep_return']:.2f}" if row["ep_return"] != "" else "-",
                            "terrain": f"{stats.terrain_level:.2f}", "sps": f"{row['steps_per_s']:.0f}"}
                    if limit_s is not None:                 # the bar's ETA counts iterations; this, the time limit
                        post["limit_in"] = f"{max(0.0, limit_s - row['wall_s']) / 60:.1f}min"
                    bar.set_postfix(post)
                out_of_time = limit_s is not None and row["wall_s"] >= limit_s
                finished = it == total or out_of_time
                stage_end = it == self.stages[self.k]["until"]
                if it % run["save_interval"] == 0 or finished or stage_end or stop["requested"]:
                    ck = self.save(it, periodic=it % run["save_interval"] == 0)
                    plot_curves(self.metrics_path, os.path.join(self.dir, "curves.png"))
                    if finished:
                        checkpoint.save_checkpoint(final, checkpoint.slim_checkpoint(ck))
                if out_of_time and it < total:
                    print(f"time limit: {row['wall_s']:.0f} s of training >= runner.max_wall_min "
                          f"{run['max_wall_min']}; saved iteration {it} to {last} and final.pt", file=sys.stderr)
                    return 0
                if stop["requested"]:                   # 128 + the signal, as a shell reports it: 130 for Ctrl-C
                    print(f"interrupted: saved iteration {it} to {last}", file=sys.stderr)
                    return 128 + stop["requested"]
            print(f"done: {final}\nnext: python evaluate.py {final}", file=sys.stderr)
            return 0
        except KeyboardInterrupt:
            kept = f"the last checkpoint stays in {self.ckpt_dir}" if os.path.isfile(last) else "no checkpoint written"
            print(f"\nquit without saving; {kept}", file=sys.stderr)
            return 128 + (stop["requested"] or signal.SIGINT)
        finally:
            for sig, handler in old_handlers.items():
                signal.signal(sig, handler)
            if bar is not None:
                bar.close()
            if self.created_dir and done == self.start:  # nothing done: no empty run folder is left behind
                shutil.rmtree(self.dir, ignore_errors=True)


def main(argv=None) -> int:
    """CLI entry point. Bad input (config key, checkpoint, flag combination) ends with one line, no traceback."""
    args = parse_args(argv)
    for flag in ("iterations", "num_envs"):
        if getattr(args, flag) is not None and getattr(args, flag) < 1:
            print(f"error: --{flag.replace('_', '-')} must be a positive integer, got {getattr(args, flag)}",
                  file=sys.stderr)
            return 2
    if args.plot:
        missing = [d for d in args.plot if not os.path.isfile(os.path.join(d, "metrics.csv"))]
        if missing:
            print(f"error: no metrics.csv in {', '.join(missing)}", file=sys.stderr)
            return 2
        try:
            check_output_dir(os.path.dirname(args.out) or ".", "--out", args.out)
        except ConfigError as e:
            print(f"error: {e}", file=sys.stderr)
            return 2
        plot_curves([os.path.join(d, "metrics.csv") for d in args.plot], args.out,
                    [os.path.basename(os.path.normpath(d)) for d in args.plot])
        print(f"wrote {args.out}")
        return 0
    try:
        run = Run(args)
    except (ConfigError, ValueError, FileNotFoundError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    return run.train(progress=not args.no_progress)


if __name__ == "__main__":
    sys.exit(main())
