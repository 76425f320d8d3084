"""Can robot.xml get up at all? A physics probe of §IV-A's four lying states, no policy involved (not in the paper).

    python standup_probe.py [--robots 256] [--iterations 10] [--keyframes 4] [--states front,back,left,right]

Per state, a cross-entropy search over open-loop motions: each robot plays its own sequence of K keyframes (the six
leg position targets within the joint ranges, the two wheel actions, a hold time each), the last one held to the end.
Score of a motion: the largest min(h / h_nominal, 1) - |g_xy| over the stand-up test's 5 s (1 = upright at nominal
height; h the base height above the ground). Each iteration refits the search to its best tenth and prints its best
score and how many motions were upright by the stand-up rule (|g_xy| < 0.3, h >= 0.8 h_nominal) at some step. An
open-loop motion cannot then balance: this shows that getting up is possible, not how well a policy does it.
"""
import argparse

import numpy as np

import config
import env as envmod
import recovery
from report import PROTOCOL
from robot import JOINT_NAMES, WHEEL


def search(state: str, n: int, iterations: int, k: int, seed: int = 0) -> list:
    """One cross-entropy search from `state`: per iteration (best score, robots upright at some step)."""
    cfg = config.default_env_config()
    cfg["sim"]["nthread"] = 1
    ctl = cfg["control"]
    default = np.array(ctl["default_joint_pos"])
    rng = np.random.default_rng(seed)
    e = envmod.WheelLeggedEnv(recovery.recovery_env_cfg(cfg, state), n, seed=1, privileged=False)
    lo, hi = np.array([e.model.joint(j).range for j in JOINT_NAMES]).T    # the legs' joint ranges (rad) ...
    lo[WHEEL], hi[WHEEL] = -1.0, 1.0                                      # ... and the wheels' actions
    leg = np.ones(len(JOINT_NAMES), bool)
    leg[WHEEL] = False
    steps = recovery.recovery_steps(e.dt)
    mu = np.concatenate([np.tile((lo + hi) / 2, k), np.full(k, 40.0)])      # hold times in policy steps
    sd = np.concatenate([np.tile((hi - lo) / 2, k), np.full(k, 25.0)])
    out = []
    for _ in range(iterations):
        x = rng.normal(mu, sd, (n, mu.size))
        tgt = np.clip(x[:, :8 * k].reshape(n, k, 8), lo, hi).transpose(1, 0, 2)
        ends = np.cumsum(np.clip(x[:, 8 * k:], 5, 150).astype(int).T, 0)
        act = np.where(leg, (tgt - default) / ctl["leg_action_scale"], tgt).astype(np.float32)
        e.reset()
        score, ever = np.full(n, -9.0), np.zeros(n, bool)
        for t in range(steps):
            e.step(act[np.minimum((t >= ends).sum(0), k - 1), np.arange(n)])
            h = e.base_pos[:, 2] - e.ground_height(e.base_pos[:, 0], e.base_pos[:, 1])
            g = np.linalg.norm(e.projected_gravity[:, :2], axis=1)
            score = np.maximum(score, np.minimum(h / e.nominal_height, 1) - g)
            ever |= e.is_upright()
        elite = np.argsort(score)[-n // 10:]
        mu, sd = x[elite].mean(0), x[elite].std(0) + 1e-3
        out.append((float(score.max()), int(ever.sum())))
    return out


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--robots", type=int, default=256, help="motions per iteration")
    p.add_argument("--iterations", type=int, default=10)
    p.add_argument("--keyframes", type=int, default=4)
    p.add_argument("--states", default=",".join(PROTOCOL["recovery"]["states"]))
    a = p.parse_args(argv)
    states = a.states.split(",")
    bad = [s for s in states if s not in PROTOCOL["recovery"]["states"]]
    if bad or min(a.robots, a.iterations, a.keyframes) < 1:
        p.error(f"--states takes {','.join(PROTOCOL['recovery']['states'])}, got {a.states!r}" if bad
                else "--robots, --iterations and --keyframes must be >= 1")
    for state in states:
        for it, (best, upright) in enumerate(search(state, a.robots, a.iterations, a.keyframes)):
            print(f"{state} iteration {it}: best score {best:.2f}, upright at some step {upright} of {a.robots}",
                  flush=True)


if __name__ == "__main__":
    main()
