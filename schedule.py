"""Training schedules: the named stage lists of config.yaml's `schedules:` that train.py runs in one process.

A stage is {name, until, set, new_env}: it runs iterations (previous until, until]; at its start train.py applies
its `set` overrides (cumulative over the stages so far, then the run's own --set on top) and rebuilds the env
from the new config, resetting every robot where `new_env` is true (a terrain change) and carrying the robots'
state over otherwise. Networks, optimizers, normalizers and the iteration count go on unchanged.
"""
import re

from config import ConfigError, apply_overrides, check_ranges

STAGE_KEYS = {"name", "until", "set", "new_env"}
# what a stage after the first may not change: the networks' shapes, the robot count and groups, the run itself
FROZEN_AFTER_START = ("runner.", "policy.", "algorithm.method", "algorithm.world_model", "algorithm.momentum_target",
                      "algorithm.student_every", "algorithm.num_steps", "env.observation.", "schedules.")
# ... but for the stand-up actor, which a later stage (or a resume) may add as a copy of the actor (not in the paper)
ADDABLE = ("policy.standup_actor_tilt",)


def stages_of(cfg: dict) -> list:
    """The checked stage list of cfg's runner.schedule; a run without a schedule (null) is one stage to
    runner.iterations. Raises ConfigError naming the schedule, the stage and the problem."""
    name = cfg["runner"]["schedule"]
    if name is None:
        if cfg["runner"]["iterations"] is None:
            raise ConfigError("runner.iterations must be set when runner.schedule is null")
        return [{"name": "train", "until": cfg["runner"]["iterations"], "set": [], "new_env": False}]
    schedules = cfg.get("schedules") or {}
    if name not in schedules:
        raise ConfigError(f"unknown schedule '{name}' (schedules in config.yaml: {sorted(schedules)})")
    stages = schedules[name]
    if not isinstance(stages, list) or not stages:
        raise ConfigError(f"schedules.{name} must be a non-empty list of stages, got {stages!r}")
    last, names, checked = 0, set(), []
    for i, st in enumerate(stages):
        where = f"schedules.{name}[{i}]"
        if not isinstance(st, dict):
            raise ConfigError(f"{where} must be a mapping with keys {sorted(STAGE_KEYS)}, got {st!r}")
        if set(st) != STAGE_KEYS:
            raise ConfigError(f"{where}: unknown or missing stage keys {sorted(set(st) ^ STAGE_KEYS)} "
                              f"(a stage has {sorted(STAGE_KEYS)})")
        where = f"schedules.{name}[{i}] ({st['name']})"
        if not (isinstance(st["name"], str) and re.fullmatch(r"[A-Za-z0-9_-]+", st["name"])) or st["name"] in names:
            raise ConfigError(f"{where}: name must be a unique word of letters, digits, - and _")
        names.add(st["name"])
        until = st["until"]
        if isinstance(until, bool) or not isinstance(until, int) or until <= last:
            raise ConfigError(f"{where}: until must be an integer iteration above the previous stage's {last}, "
                              f"got {until!r}")
        last = until
        if not isinstance(st["new_env"], bool):
            raise ConfigError(f"{where}: new_env must be true or false, got {st['new_env']!r}")
        if not (isinstance(st["set"], list) and all(isinstance(s, str) and "=" in s for s in st["set"])):
            raise ConfigError(f"{where}: set must be a list of KEY=VALUE strings, got {st['set']!r}")
        if i > 0:
            for item in st["set"]:
                key = item.split("=", 1)[0].strip()
                if (key.startswith(FROZEN_AFTER_START) or key + "." in FROZEN_AFTER_START) and key not in ADDABLE:
                    raise ConfigError(f"{where}: '{key}' can only be set in the first stage (it fixes the "
                                      "networks, the robots or the run)")
        checked.append(st)
    return checked


def total_iterations(cfg: dict, stages: list) -> int:
    """runner.iterations where given (it may end a schedule early or run its last stage longer), else the
    last stage's until."""
    n = cfg["runner"]["iterations"]
    if n is None:
        return stages[-1]["until"]
    if isinstance(n, bool) or not isinstance(n, int) or n < 1:
        raise ConfigError(f"runner.iterations must be a positive integer or null, got {n!r}")
    return n


def stage_index(stages: list, iteration: int) -> int:
    """The stage that runs `iteration` (1-based; 0, before the first, is the first stage's); past the last
    stage's until, the last stage goes on."""
    for k, st in enumerate(stages):
        if iteration <= st["until"]:
            return k
    return len(stages) - 1


def stage_config(base: dict, stages: list, k: int, overrides: list) -> dict:
    """Stage k's config: `base` with the `set` lists of stages 0..k, then the run's own `overrides` on top."""
    cfg = base
    for i, st in enumerate(stages[:k + 1]):
        try:
            cfg = apply_overrides(cfg, st["set"])
        except ConfigError as e:
            raise ConfigError(f"schedules.{base['runner']['schedule']}[{i}] ({st['name']}): {e}") from None
    cfg = apply_overrides(cfg, overrides)
    check_ranges(cfg)
    return cfg
