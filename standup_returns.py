"""What do the rewards pay for getting up? The return of a lying start, three ways (not in the paper).

    python standup_returns.py CKPT [--robots 32] [--commands stand|train] [--set KEY=VALUE ...]

From each of §IV-A's four lying states (the stand-up test's scene: flat ground, 5 s, no noise), CKPT's reward
terms are summed over robots that
- play the reference stand-up (algorithm.standup_ref's motion, β = 1) until upright, then CKPT's teacher acts;
- leave it to CKPT's teacher alone;
- hold the default pose (action 0) where they lie.
`--commands stand` keeps the stand-up test's zero commands, `train` draws them as CKPT's training did. Printed per
state: the mean over robots of each group of terms over the 5 s, their total, the return discounted by CKPT's
algorithm.gamma from the first step, and the share that was upright (env.is_upright) at some step. Where the
default pose's discounted return is the highest, PPO has no reason to learn to get up (docs/experiments.md#lying-pays).
`--set` overrides the scene's env config (env.rewards...), so a change to the rewards can be read before training.
"""
import argparse
import copy

import numpy as np

import evaluate
import recovery
from config import ConfigError
from report import PROTOCOL
from standup_ref import StandupReference

GROUPS = {   # columns of the table: Table III's terms grouped by what they pay for
    "tracking": ("tracking_lin_vel", "tracking_ang_vel"),
    "orientation": ("orientation",),
    "pose bias": ("joint_pos_bias", "leg_pos_bias", "feet_distance", "hip_rate"),
    "smoothness": ("torques", "dof_acc", "action_rate", "action_smoothness"),
}
WAYS = ("reference", "policy", "default pose")


def play(cfg, agent, ckpt, scene: dict, state_index: int, ref: StandupReference, way: str, n: int, seed: int) -> dict:
    """n robots of `scene` for the stand-up test's time, played `way`: {term: mean sum}, discounted, upright share."""
    env = evaluate.make_env(scene, n, seed, ckpt, privileged=True)
    act = evaluate.make_actor(agent, "teacher")
    obs = env.reset()
    gamma, sums, disc = cfg["algorithm"]["gamma"], np.zeros(len(env.reward_terms)), 0.0
    up = np.zeros(n, bool)
    for t in range(recovery.recovery_steps(env.dt)):
        a = act(obs).astype(np.float64)
        if way == "default pose":
            a[:] = 0.0
        elif way == "reference":
            r = ref.actions_for(np.full(n, state_index), env.episode_step.copy(), up)
            a = np.where(np.isnan(r), a, r)
        before = env.episode_sums.copy()
        obs, reward, done, _ = env.step(a)
        sums += np.where(done[:, None], 0.0, env.episode_sums - before).mean(0)   # a reset zeroes its row
        disc += gamma ** t * reward.mean()
        up |= env.is_upright()
    return {"terms": dict(zip(env.reward_terms, sums)), "discounted": disc, "upright": up.mean()}


def table(state: str, rows: dict) -> list:
    """Markdown lines of one state's three ways."""
    lines = [f"\n{state}\n", "| way | " + " | ".join(GROUPS) + " | other | total | discounted | upright |",
             "|---" * (len(GROUPS) + 5) + "|"]
    for way, r in rows.items():
        grouped = [sum(r["terms"].get(k, 0.0) for k in keys) for keys in GROUPS.values()]
        total = sum(r["terms"].values())
        cells = [*grouped, total - sum(grouped), total, r["discounted"]]
        lines.append(f"| {way} | " + " | ".join(f"{v:.1f}" for v in cells) + f" | {100 * r['upright']:.0f} % |")
    return lines


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("checkpoint")
    p.add_argument("--robots", type=int, default=32)
    p.add_argument("--commands", choices=("stand", "train"), default="stand")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="env config override")
    a = p.parse_args(argv)
    if a.robots < 1:
        p.error(f"--robots must be >= 1, got {a.robots}")
    try:
        cfg, agent, ckpt = evaluate.load_agent(a.checkpoint)
        states = list(PROTOCOL["recovery"]["states"])
        ref = StandupReference(cfg["algorithm"]["standup_ref"], states)
        scenes = []
        for state in states:
            scene = recovery.recovery_env_cfg(cfg["env"], state, overrides=a.set)
            if a.commands == "train":
                scene["commands"] = copy.deepcopy(cfg["env"]["commands"])
            scenes.append(scene)
    except (evaluate.EvalError, ConfigError) as e:      # a bad checkpoint, override or reference file
        p.exit(2, f"error: {e}\n")
    print(f"{a.checkpoint}, commands {a.commands}, {a.robots} robots a way, sums over "
          f"{PROTOCOL['recovery']['limit_s']} s" + "".join(f", --set {s}" for s in a.set))
    for i, (state, scene) in enumerate(zip(states, scenes)):
        rows = {way: play(cfg, agent, ckpt, scene, i, ref, way, a.robots, a.seed) for way in WAYS}
        print("\n".join(table(state, rows)), flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
