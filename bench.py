"""Benchmarks of the environment and the learner: python bench.py env|update ...

    python bench.py env [--num-envs N] [--seconds S] [--set KEY=VALUE ...]

times raw `Batch.step` against the full `env.step` (robot steps per second of each);

    python bench.py update [--config FILE] [--set KEY=VALUE ...] [--num-envs N] [--trials K] [--dims OBS PRIV H ACT]

times one `DynaWM.update` on a synthetic rollout at the configured sizes and counts its FLOPs. Each prints one JSON
line; docs/benchmarks.md gives the numbers measured. The evaluation's physics timing, which needs a checkpoint, is
`evaluate.py CKPT --bench`.
"""
import argparse
import json
import time

import mujoco
import numpy as np
import torch

from config import load_config
from dynawm import Agent, DynaWM, Rollout, gaussian_log_prob, variant_name
from env import WheelLeggedEnv
from robot import WHEEL


# ----------------------------------------------------------------------------------------------
# The environment: raw Batch.step with a fixed PD law vs the full env.step, same model, same process.
# ----------------------------------------------------------------------------------------------
def bench_env(num_envs: int, seconds: float, overrides=()) -> dict:
    """Robot control steps per second of raw physics and of env.step with random actions.

    Random actions topple a robot within about 0.5 s, and env.step then resets it; a fallen robot
    lying on the ground has several times the contacts of a standing one. So that both loops simulate
    the same mix of standing and falling robots, the raw loop (env.step's PD law on the same kind of
    random targets, and nothing else) restarts every robot from the home pose each 0.5 s, untimed.
    """
    cfg = load_config(None, overrides)["env"]
    env = WheelLeggedEnv(cfg, num_envs, seed=0)
    env.reset()
    rng = np.random.default_rng(0)
    actions = lambda: rng.uniform(-1, 1, (num_envs, 8)).astype(np.float32)  # noqa: E731
    home = np.repeat(env.model.keyframe("home").id, num_envs)
    start = env._qpos.copy()

    ctl = env.cfg["control"]
    scale = np.where(np.isin(np.arange(8), WHEEL), ctl["wheel_action_scale"], ctl["leg_action_scale"])

    def raw_step():
        # the same PD law and random targets as env.step's, with nothing else around Batch.step
        target = scale * actions()
        q_target = np.where(np.isin(np.arange(8), WHEEL), 0.0, env.default_joint_pos + target)
        qd_target = np.where(np.isin(np.arange(8), WHEEL), target, 0.0)
        for _ in range(env.decimation):
            q = env._qpos[:, env.joint_qpos]
            qd = env._qvel[:, env.joint_dof]
            env._ctrl[:] = np.clip(env.kp0 * (q_target - q) + env.kd0 * (qd_target - qd),
                                   -env.torque_limit, env.torque_limit)
            env.batch.step()

    def restart():
        env.batch.reset(keyframe=home, stage=int(mujoco.mjtStage.mjSTAGE_NONE))
        env._qpos[:] = start
        env.batch.forward()

    def timed(fn, restart_every=None):
        fn()
        n, busy = 0, 0.0
        while busy < seconds:
            if restart_every and n % restart_every == 0:
                restart()
            t0 = time.perf_counter()
            fn()
            busy += time.perf_counter() - t0
            n += 1
        return n * num_envs / busy

    # time spent inside Batch.step during env.step: the share of env.step that is physics, whatever
    # the states; the rest is our numpy (observations, rewards, PD, resets)
    physics = [0.0]
    physics_step = env._physics_step

    def timed_physics_step(failed):
        t0 = time.perf_counter()
        out = physics_step(failed)
        physics[0] += time.perf_counter() - t0
        return out

    env._physics_step = timed_physics_step
    t0 = time.perf_counter()
    env_sps = timed(lambda: env.step(actions()))
    physics_share = physics[0] / (time.perf_counter() - t0)
    raw_sps = timed(raw_step, restart_every=int(round(0.5 / env.dt)))
    return {"num_envs": num_envs, "raw_steps_per_s": round(raw_sps), "env_steps_per_s": round(env_sps),
            "ratio": round(env_sps / raw_sps, 3), "env_physics_share": round(physics_share, 3)}


# ----------------------------------------------------------------------------------------------
# The learner: one DynaWM.update on a synthetic rollout, against a plain matmul.
# ----------------------------------------------------------------------------------------------
def matmul_gflops(n: int = 2048, repeats: int = 10, trials: int = 3) -> float:
    """Plain float32 n×n matmul throughput on this machine, best of `trials` (the learner's reference)."""
    a, b = torch.randn(n, n), torch.randn(n, n)
    a @ b
    best = float("inf")
    for _ in range(trials):
        t0 = time.perf_counter()
        for _ in range(repeats):
            a @ b
        best = min(best, time.perf_counter() - t0)
    return 2 * n ** 3 * repeats / best / 1e9


def bench_update(cfg: dict, num_envs: int, num_obs: int, num_privileged: int, history_len: int,
                 num_actions: int, trials: int = 3) -> dict:
    """Time DynaWM.update on a synthetic rollout of the configured size (no env; best of `trials`, since the
    machine may be shared), count its matmul FLOPs with torch's FlopCounterMode, and time the per-step
    inference that collection adds to the simulation."""
    from torch.utils.flop_counter import FlopCounterMode
    agent = Agent(cfg, num_obs, num_privileged, history_len, num_actions)
    trainer = DynaWM(agent, cfg, num_envs, "cpu")
    T = cfg["algorithm"]["num_steps"]
    buf = Rollout(agent, T, num_envs, num_actions, "cpu")
    for name in ("obs", "hist", "priv", "next_priv", "actions", "mean", "rewards", "values"):
        x = getattr(buf, name)
        if x is not None:
            x.normal_()
    buf.dones.bernoulli_(0.01)
    buf.log_prob.copy_(gaussian_log_prob(buf.actions, buf.mean, buf.log_std))
    trainer.update(buf)                                               # warm-up
    with FlopCounterMode(display=False) as counter:
        trainer.update(buf)
    update_s = float("inf")
    for _ in range(trials):
        t0 = time.perf_counter()
        trainer.update(buf)
        update_s = min(update_s, time.perf_counter() - t0)
    o, s, h = buf.obs[0], buf.priv[0] if buf.priv is not None else None, buf.hist[0] if buf.hist is not None else None
    t0 = time.perf_counter()
    with torch.no_grad():
        for _ in range(T):
            trainer._act_mean(o, s, h)
            agent.value(s, h)
    infer_s = time.perf_counter() - t0
    flops = counter.get_total_flops()
    mm = matmul_gflops()
    return {"variant": variant_name(cfg), "num_envs": num_envs, "samples": T * num_envs,
            "update_s": round(update_s, 3), "inference_s_per_iteration": round(infer_s, 3),
            "update_gflop": round(flops / 1e9, 2), "learner_gflops": round(flops / update_s / 1e9, 1),
            "matmul_gflops": round(mm, 1), "fraction_of_matmul": round(flops / update_s / 1e9 / mm, 3)}


# ----------------------------------------------------------------------------------------------
# Command line
# ----------------------------------------------------------------------------------------------
def main(argv=None) -> None:
    """CLI: `env` (bench_env) or `update` (bench_update); prints the result as one JSON line."""
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = p.add_subparsers(dest="what", required=True, metavar="env|update")
    e = sub.add_parser("env", help="benchmark raw physics against env.step")
    e.add_argument("--num-envs", type=int, default=1024)
    e.add_argument("--seconds", type=float, default=10.0)
    e.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                   help="config override, e.g. --set env.terrain.mode=flat")
    u = sub.add_parser("update", help="time one update on a synthetic rollout")
    u.add_argument("--config", default="config.yaml")
    u.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="config override")
    u.add_argument("--num-envs", type=int, default=None)
    u.add_argument("--trials", type=int, default=3, help="timed updates; the best one counts")
    u.add_argument("--dims", type=int, nargs=4, default=[30, 236, 5, 8], metavar=("OBS", "PRIV", "H", "ACT"),
                   help="observation sizes of the synthetic rollout (default: this repo's env)")
    a = p.parse_args(argv)
    if a.what == "env":
        print(json.dumps(bench_env(a.num_envs, a.seconds, a.set)))
    else:
        cfg = load_config(a.config, a.set)
        n = a.num_envs or cfg["runner"]["num_envs"]
        print(json.dumps(bench_update(cfg, n, *a.dims, trials=a.trials)))


if __name__ == "__main__":
    main()
