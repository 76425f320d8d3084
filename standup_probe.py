"""Can robot.xml get up at all? A physics probe of §IV-A's four lying states, no policy involved (not in the paper).

    python standup_probe.py [--robots 256] [--iterations 10] [--keyframes 4] [--states front,back,left,right]
                            [--max-action A] [--save standup_refs.json]

Per state, a cross-entropy search over open-loop motions: each robot plays its own sequence of K keyframes (the six
leg position targets within the joint ranges, the two wheel actions, a hold time each), the last one held to the end.
`--max-action A` keeps the legs' targets within A action units of the default pose (A x leg_action_scale rad): a
policy's exploration noise is about 0.5 units, and the motions found without a bound drive the legs to their limits.
Score of a motion: the largest min(h / h_nominal, 1) - |g_xy| over the stand-up test's 5 s (1 = upright at nominal
height; h the base height above the ground). Each iteration refits the search to its best tenth and prints its best
score and how many motions were upright by the stand-up rule (|g_xy| < 0.3, h >= 0.8 h_nominal) at some step. An
open-loop motion cannot then balance: this shows that getting up is possible, not how well a policy does it.

At the end, the search's mean and its last iteration's best motions are each replayed from `--robots` fresh lying
starts (new pose offsets and joint draws); the one upright at some step most often is the state's motion, printed
with that rate. A side (left, right) takes the other side's motion mirrored where that is upright more often.
`--save` writes them as the reference stand-up (standup_ref.py reads it).
"""
import argparse
import json
import sys

import numpy as np

import config
import env as envmod
import recovery
from report import PROTOCOL
from robot import JOINT_NAMES, WHEEL

CANDIDATES = 8              # the last iteration's best motions replayed beside the mean
MIRROR = [4, 5, 6, 7, 0, 1, 2, 3]   # action order with the legs swapped (JOINT_NAMES: L then R)
SIDES = {"left": "right", "right": "left"}


class _Scene:
    """n robots lying in `state`, flat ground, no noise; motions as (n, P) parameter rows."""

    def __init__(self, state: str, n: int, k: int, max_action: float = np.inf):
        cfg = config.default_env_config()
        cfg["sim"]["nthread"] = 1
        self.ctl, self.k = cfg["control"], k
        self.e = envmod.WheelLeggedEnv(recovery.recovery_env_cfg(cfg, state), n, seed=1, privileged=False)
        lo, hi = np.array([self.e.model.joint(j).range for j in JOINT_NAMES]).T   # the legs' joint ranges (rad) ...
        lo[WHEEL], hi[WHEEL] = -1.0, 1.0                                          # ... and the wheels' actions
        default, reach = np.array(self.ctl["default_joint_pos"]), max_action * self.ctl["leg_action_scale"]
        leg = np.isin(np.arange(len(JOINT_NAMES)), WHEEL, invert=True)
        lo[leg], hi[leg] = np.maximum(lo, default - reach)[leg], np.minimum(hi, default + reach)[leg]
        self.lo, self.hi = lo, hi
        self.leg = np.ones(len(JOINT_NAMES), bool)
        self.leg[WHEEL] = False
        self.steps = recovery.recovery_steps(self.e.dt)

    def decode(self, x: np.ndarray):
        """Parameter rows -> (actions (n, K, 8) in the policy's action units, keyframe end steps (n, K))."""
        k, n = self.k, len(x)
        tgt = np.clip(x[:, :8 * k].reshape(n, k, 8), self.lo, self.hi)
        ends = np.cumsum(np.clip(x[:, 8 * k:], 5, 150).astype(int), 1)
        default = np.array(self.ctl["default_joint_pos"])
        act = np.where(self.leg, (tgt - default) / self.ctl["leg_action_scale"], tgt).astype(np.float32)
        return act, ends

    def play(self, x: np.ndarray):
        """Play the motions `x` (n rows) from fresh lying starts: (score, upright at some step) per robot."""
        return self.play_actions(*self.decode(x))

    def play_actions(self, act: np.ndarray, ends: np.ndarray):
        """play, of motions given as actions (n, K, 8) and keyframe end steps (n, K)."""
        e, n = self.e, len(act)
        e.reset()
        score, ever = np.full(n, -9.0), np.zeros(n, bool)
        for t in range(self.steps):
            e.step(act[np.arange(n), np.minimum((t >= ends).sum(1), self.k - 1)])
            h = e.base_pos[:, 2] - e.ground_height(e.base_pos[:, 0], e.base_pos[:, 1])
            g = np.linalg.norm(e.projected_gravity[:, :2], axis=1)
            score = np.maximum(score, np.minimum(h / e.nominal_height, 1) - g)
            ever |= e.is_upright()
        return score, ever


def mirrored_rate(state: str, act: np.ndarray, ends: np.ndarray, n: int) -> float:
    """Upright rate from `n` fresh starts in `state` of the motion (act (K, 8), ends (K,)) mirrored left to right:
    the legs' actions swapped (both legs share sign conventions, robot.xml is symmetric)."""
    s = _Scene(state, n, len(ends))
    mirror = act[:, MIRROR].astype(np.float32)
    return float(s.play_actions(np.repeat(mirror[None], n, 0), np.repeat(ends[None], n, 0))[1].mean())


def search(state: str, n: int, iterations: int, k: int, seed: int = 0, max_action: float = np.inf) -> list:
    """One cross-entropy search from `state`: per iteration (best score, robots upright at some step)."""
    return _search(state, n, iterations, k, seed, max_action)[0]


def _search(state: str, n: int, iterations: int, k: int, seed: int = 0, max_action: float = np.inf):
    """search's history, and the state's motion: (actions (K, 8), end steps (K,), upright rate from fresh starts,
    the horizon in policy steps)."""
    s = _Scene(state, n, k, max_action)
    rng = np.random.default_rng(seed)
    mu = np.concatenate([np.tile((s.lo + s.hi) / 2, k), np.full(k, 40.0)])      # hold times in policy steps
    sd = np.concatenate([np.tile((s.hi - s.lo) / 2, k), np.full(k, 25.0)])
    out = []
    for _ in range(iterations):
        x = rng.normal(mu, sd, (n, mu.size))
        score, ever = s.play(x)
        order = np.argsort(score)
        mu, sd = x[order[-n // 10:]].mean(0), x[order[-n // 10:]].std(0) + 1e-3
        out.append((float(score.max()), int(ever.sum())))
    candidates = np.vstack([mu, x[order[::-1][:CANDIDATES]]])
    rates = [float(s.play(np.repeat(c[None], n, 0))[1].mean()) for c in candidates]
    act, ends = s.decode(candidates[int(np.argmax(rates))][None])
    return out, (act[0], ends[0], max(rates), s.steps)


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--robots", type=int, default=256, help="motions per iteration")
    p.add_argument("--iterations", type=int, default=10)
    p.add_argument("--keyframes", type=int, default=4)
    p.add_argument("--states", default=",".join(PROTOCOL["recovery"]["states"]))
    p.add_argument("--max-action", type=float, default=np.inf,
                   help="the legs' targets within this many action units of the default pose (default: joint ranges)")
    p.add_argument("--save", default="", help="write each state's motion here (JSON, standup_ref.py's format)")
    a = p.parse_args(argv)
    states = a.states.split(",")
    bad = [s for s in states if s not in PROTOCOL["recovery"]["states"]]
    if bad or min(a.robots, a.iterations, a.keyframes) < 1 or not a.max_action > 0:
        p.error(f"--states takes {','.join(PROTOCOL['recovery']['states'])}, got {a.states!r}" if bad
                else "--robots, --iterations and --keyframes must be >= 1, --max-action > 0")
    refs = {}
    for state in states:
        history, (act, ends, rate, horizon) = _search(state, a.robots, a.iterations, a.keyframes,
                                                      max_action=a.max_action)
        for it, (best, upright) in enumerate(history):
            print(f"{state} iteration {it}: best score {best:.2f}, upright at some step {upright} of {a.robots}",
                  flush=True)
        print(f"{state} motion: upright at some step from {100 * rate:.1f} % of {a.robots} fresh starts", flush=True)
        refs[state] = {"actions": act.astype(float), "end_steps": ends, "upright_rate": rate, "horizon_steps": horizon,
                       "from": state}
    for state, other in SIDES.items():      # a side's search may stall where its mirror image's found a way up
        if state in refs and other in refs and refs[other]["from"] == other:
            rate = mirrored_rate(state, refs[other]["actions"], refs[other]["end_steps"], a.robots)
            print(f"{state}: {other}'s motion mirrored is upright at some step from {100 * rate:.1f} %", flush=True)
            if rate > refs[state]["upright_rate"]:
                refs[state] = {**refs[other], "actions": refs[other]["actions"][:, MIRROR], "upright_rate": rate,
                               "from": f"{other}, mirrored"}
    for r in refs.values():
        r["actions"], r["end_steps"] = np.round(r["actions"], 4).tolist(), r["end_steps"].tolist()
    if a.save:
        with open(a.save, "w") as f:
            json.dump({"command": " ".join(["python standup_probe.py", *(sys.argv[1:] if argv is None else argv)]),
                       "keyframes": a.keyframes,
                       "states": refs}, f)
        print(f"wrote {a.save}")


if __name__ == "__main__":
    main()
