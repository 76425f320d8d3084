"""Which contact-cued hop climbs box stairs? A search over the reference hop's parameters (not in the paper).

    python hop_probe.py CKPT [--robots 128] [--iterations 12] [--risers 0.12,0.16] [--steps 4] [--wheel-phases 3]
                             [--brake] [--lookahead 0.2] [--init FILE] [--command-vx 0.4] [--seed 0] [--save FILE]

The reference hop of env.rewards.hop_ref_cue: contact starts when the leading wheel touches a riser, an event the
student can sense; crouch, extension and tuck then run on time (hop_ref_times). Played over CKPT's teacher on box
stairs (hop_check.run_reference_hop: 32 cm treads, `--steps` steps, `--command-vx` 0.4 m/s, 0.5 m of run-up,
noise on), each candidate is one set of the hop's parameters: the knee angle of each phase (hop_ref_knee), the hips'
lean (hop_ref_lean), the wheels' action (hop_ref_wheel, in the first --wheel-phases phases, the teacher's after
them), the two phase times (hop_ref_times) and, with --brake, the brake after the landing (hop_ref_brake_s and
hop_ref_brake_wheel: how long and at which wheel action). A candidate plays on one robot per riser. Its score is
the mean over them of the treads reached, plus half the highest both wheels' bottoms came at once as a share of the
riser (up to 1: a signal before any tread is reached; one wheel alone rises when a robot tips over), minus 0.5 for a
fall.

A cross-entropy search refits to the best tenth each iteration and prints the best and the elite's mean score. The
search's last mean and its best candidates are then replayed on 16 robots per riser; the best of them is printed as
the `--set` overrides that `evaluate.py CKPT --reference-hop` takes, and `--save` writes it as JSON (`--init` starts
a search from such a file). In the search a touch's clock ends 2 s after it (the config's tuck window at the widest
times); in evaluate.py and training it ends hop_ref_times[1] + 1 s after it, so a stuck robot may try again sooner
there.
"""
import argparse
import json
import os
import sys
import time

import mujoco
import numpy as np

import hop_check
from robot import JOINT_NAMES, KNEE, ROBOT_XML, WHEEL
from stair_aids import contact_phase, phase_actions

ELITE = 0.1                  # the share of candidates the search refits to
REPLAYS = 4                  # the last iteration's best candidates replayed beside the mean
REPLAY_ROBOTS = 16           # robots per riser of a replay
KNOBS = ("knee", "lean", "wheel", "times", "brake")
BRAKE_MAX_S = 0.6            # s, the longest brake the search tries
# the env's clocks run as long as any candidate's: a touch's for 2 s, a landing's brake for BRAKE_MAX_S
SEARCH_OVERRIDES = ("env.rewards.hop_ref_cue=contact", "env.rewards.hop_ref_times=[0.0,1.0]",
                    f"env.rewards.hop_ref_brake_s={BRAKE_MAX_S}")


def decode(x: np.ndarray, knee_range, wheel_phases: int, brake: bool = False) -> dict:
    """Parameter rows (n, 13) -> per-phase knee (rad), lean (rad), wheel (action in the first `wheel_phases` phases,
    NaN: the teacher's after them; none with 0), the phase times (s after the touch where the extension and the
    tuck begin) and the brake (s after the landing, wheel action; 0 s without `brake`), each (n, 3) or (n, 2)."""
    d = np.clip(x[:, 9:11], 0.02, 0.6)
    wheel = np.clip(x[:, 6:9], -1.0, 1.0)
    wheel[:, wheel_phases:] = np.nan
    brake_s = np.clip(x[:, 11], 0.0, BRAKE_MAX_S) if brake else np.zeros(len(x))
    return {"knee": np.clip(x[:, 0:3], *knee_range), "lean": np.clip(x[:, 3:6], -0.8, 0.8),
            "wheel": wheel if wheel_phases else np.zeros((len(x), 0)),
            "times": np.stack([d[:, 0], d[:, 0] + d[:, 1]], 1),
            "brake": np.stack([brake_s, np.clip(x[:, 12], -1.0, 1.0)], 1)}


def initial_search(init: str) -> tuple:
    """(mean, std) of the search's first iteration: the distance cue's hop with slow wheels, or a saved hop's
    parameters (`init`, a --save file) with a narrower spread."""
    mu = np.array([1.6, 0.6, 2.2, 0.0, 0.0, 0.5, 0.3, 0.3, 0.3, 0.15, 0.15, 0.2, 0.3])
    sd = np.array([0.5, 0.5, 0.5, 0.4, 0.4, 0.4, 0.6, 0.6, 0.6, 0.15, 0.15, 0.15, 0.5])
    if not init:
        return mu, sd
    with open(init) as f:
        h = json.load(f)
    wheel = [np.nan if w is None else w for w in h["wheel"]] + [np.nan] * (3 - len(h["wheel"]))
    brake = h.get("brake") or [np.nan, np.nan]                # files saved before the brake was searched
    saved = np.array([*h["knee"], *h["lean"], *wheel, h["times"][0], h["times"][1] - h["times"][0], *brake], float)
    return np.where(np.isnan(saved), mu, saved), sd / 2


def per_robot_reference(rows: dict):
    """env -> (N, 8) actions of the contact-cued reference hop with one parameter set per robot (`rows`: knee, lean,
    wheel, times and brake as decode gives them, one row per robot): StairAids.hop_ref_actions's hop with the robot's
    own hop_ref_* values, its tuck ending hop_ref_times[1] + 1 s after the touch."""
    def reference(env):
        t = env.aids.since_touch
        phase = contact_phase(t, rows["times"].T)
        phase = np.where(np.nan_to_num(t, nan=-1.0) > rows["times"][:, 1] + 1.0, -1, phase)
        out = phase_actions(phase, rows["knee"], rows["lean"], rows["wheel"], env.default_joint_pos,
                            env.cfg["control"]["leg_action_scale"])
        braking = (phase < 0) & (np.nan_to_num(env.aids.since_landing, nan=np.inf) < rows["brake"][:, 0])
        out[:, WHEEL] = np.where(braking[:, None], rows["brake"][:, 1:2], out[:, WHEEL])
        return out
    return reference


def play(agent, ckpt, cfg_env, params: dict, risers, num_steps: int, seed: int, lookahead: float,
         command_vx: float = 0.4):
    """Each parameter row on one robot per riser: (score per row, reached the first tread, fell), the last two
    per robot (row-major: row i on robots i * len(risers) ...)."""
    L = len(risers)
    rows = {k: np.repeat(v, L, 0) for k, v in params.items()}            # robot j plays row j // L, lane j % L
    res = hop_check.run_reference_hop(agent, ckpt, cfg_env, risers, len(rows["knee"]) // L, seed, noise=True,
                                      overrides=SEARCH_OVERRIDES + (f"env.rewards.hop_ref_lookahead={lookahead}",),
                                      num_steps=num_steps, command_vx=command_vx,
                                      episode_s=3.0 + 1.2 * num_steps, start_x=1.5,
                                      reference=per_robot_reference(rows))
    lift = np.minimum(res["lift"] / res["riser"], 1.0)
    score = (res["treads"] + 0.5 * lift - 0.5 * res["fell"]).reshape(-1, L).mean(1)
    return score, res["treads"] >= 1, res["fell"]


def search(loaded: tuple, n: int, iterations: int, risers, num_steps: int, wheel_phases: int, seed: int = 0,
           lookahead: float = 0.2, init: str = "", command_vx: float = 0.4, brake: bool = False, log=print) -> dict:
    """The cross-entropy search over the teacher of `loaded` (evaluate.load_agent's cfg, agent, ckpt); returns the
    chosen hop: its overrides, score and replay rates."""
    cfg, agent, ckpt = loaded
    cfg_env = cfg["env"]
    cfg_env = {**cfg_env, "sim": {**cfg_env["sim"], "nthread": 1}}
    knee_range = tuple(mujoco.MjModel.from_xml_path(ROBOT_XML).joint(JOINT_NAMES[KNEE[0]]).range)
    rng = np.random.default_rng(seed)
    mu, sd = initial_search(init)
    start = time.time()
    for it in range(iterations):
        x = rng.normal(mu, sd, (n, mu.size))
        score, first, fell = play(agent, ckpt, cfg_env, decode(x, knee_range, wheel_phases, brake), risers, num_steps,
                                  seed + it, lookahead, command_vx)
        elite = np.argsort(score)[-max(2, int(ELITE * n)):]
        mu, sd = x[elite].mean(0), x[elite].std(0) + 1e-3
        log(f"iteration {it}: best score {score.max():.2f}, elite mean {score[elite].mean():.2f}, reached the first "
            f"tread {100 * first.mean():.0f} %, fell {100 * fell.mean():.0f} % of {len(first)} robots; ETA "
            f"{(time.time() - start) / (it + 1) * (iterations - it - 1) / 60:.0f} min")
    candidates = np.vstack([mu, x[elite[::-1][:REPLAYS]]])
    best = None
    for c in candidates:
        p = decode(np.repeat(c[None], REPLAY_ROBOTS, 0), knee_range, wheel_phases, brake)
        score, first, fell = play(agent, ckpt, cfg_env, p, risers, num_steps, seed + 1000, lookahead, command_vx)
        if best is None or score.mean() > best["score"]:
            best = {"score": float(score.mean()), "reached_first": float(first.mean()), "fell": float(fell.mean()),
                    **{k: [None if np.isnan(v) else round(float(v), 3) for v in p[k][0]] for k in KNOBS}}
    best["overrides"] = [f"env.rewards.hop_ref_{k}={json.dumps(best[k]).replace(' ', '')}" for k in KNOBS[:-1]] + \
        [f"env.rewards.hop_ref_brake_s={best['brake'][0]}", f"env.rewards.hop_ref_brake_wheel={best['brake'][1]}",
         "env.rewards.hop_ref_cue=contact", f"env.rewards.hop_ref_lookahead={lookahead}"]
    log(f"chosen hop: score {best['score']:.2f}, reached the first tread {100 * best['reached_first']:.0f} %, fell "
        f"{100 * best['fell']:.0f} % ({REPLAY_ROBOTS} robots per riser)")
    log("  " + " ".join(f"--set {o}" for o in best["overrides"]))
    return best


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("checkpoint")
    p.add_argument("--robots", type=int, default=128, help="candidates per iteration (each on one robot per riser)")
    p.add_argument("--iterations", type=int, default=12)
    p.add_argument("--risers", default="0.12,0.16", help="m, comma-separated")
    p.add_argument("--steps", type=int, default=4, help="steps of each flight")
    p.add_argument("--wheel-phases", type=int, default=3, choices=range(4),
                   help="phases whose wheel action the search sets (the teacher's after them; 0: throughout)")
    p.add_argument("--brake", action="store_true",
                   help="also search a brake after the landing (hop_ref_brake_s, hop_ref_brake_wheel)")
    p.add_argument("--init", default="", help="start the search from a hop that --save wrote")
    p.add_argument("--lookahead", type=float, default=0.2,
                   help="m, hop_ref_lookahead: a touch's clock also ends once no riser is this close ahead")
    p.add_argument("--command-vx", type=float, default=0.4, help="m/s, the lanes' forward command")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--save", default="", help="write the chosen hop here (JSON)")
    a = p.parse_args(argv)
    try:
        risers = [float(r) for r in a.risers.split(",")]
    except ValueError:
        p.error(f"--risers takes comma-separated heights in m, got {a.risers!r}")
    if min(a.robots, a.iterations, a.steps) < 1 or min(risers) <= 0 or min(a.lookahead, a.command_vx) <= 0:
        p.error("--robots, --iterations, --steps, --lookahead, --command-vx and every riser must be > 0")
    if a.save and not os.path.isdir(os.path.dirname(os.path.abspath(a.save))):
        p.error(f"--save {a.save}: no such folder")
    from evaluate import EvalError, load_agent
    try:
        loaded = load_agent(a.checkpoint)
        initial_search(a.init)
    except (EvalError, OSError, KeyError, ValueError, TypeError) as e:
        p.error(f"--init {a.init}: not a hop that --save wrote ({e})" if a.init and not isinstance(e, EvalError)
                else str(e))
    best = search(loaded, a.robots, a.iterations, risers, a.steps, a.wheel_phases, a.seed,
                  a.lookahead, a.init, a.command_vx, a.brake, log=lambda s: print(s, flush=True))
    if a.save:
        with open(a.save, "w") as f:
            json.dump({"command": " ".join(["python hop_probe.py", *(sys.argv[1:] if argv is None else argv)]),
                       **best}, f, indent=1)
        print(f"wrote {a.save}")


if __name__ == "__main__":
    main()
