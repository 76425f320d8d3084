"""Seeing a checkpoint climb: offscreen video of the stairs lanes (mujoco.Renderer) and the interactive viewer.

evaluate.py's --video and --view; the checkpoint, policy and scene helpers are evaluate.py's, imported inside the
functions (evaluate -> video at module level, never the other way), as are mujoco, PIL and env.py.
"""
from __future__ import annotations

import os
import sys
import time

import numpy as np

from report import PROTOCOL, EvalError, _lane


VIDEO_LANES = [_lane(0.32, 0.16, 10), _lane(0.26, 0.20, 10), _lane(0.30, 0.20, 13)]
_GL_HELP = ("no OpenGL backend for offscreen rendering (MUJOCO_GL={gl}: {err}). Install Mesa's EGL "
            "(Debian/Ubuntu: apt-get install libegl1 libgl1-mesa-dri) and run with MUJOCO_GL=egl, or OSMesa "
            "(apt-get install libosmesa6) with MUJOCO_GL=osmesa")


def _write_frames(path: str, frames: list, fps: float, log=print) -> str:
    """mp4 through the ffmpeg binary when there is one, else an animated GIF beside `path`."""
    import shutil
    import subprocess
    from PIL import Image
    ffmpeg = shutil.which("ffmpeg")
    if path.lower().endswith(".mp4") and ffmpeg:
        h, w, _ = frames[0].shape
        cmd = [ffmpeg, "-y", "-loglevel", "error", "-f", "rawvideo", "-pix_fmt", "rgb24", "-s", f"{w}x{h}",
               "-r", str(fps), "-i", "-", "-pix_fmt", "yuv420p", "-vf", "pad=ceil(iw/2)*2:ceil(ih/2)*2", path]
        subprocess.run(cmd, input=b"".join(f.tobytes() for f in frames), check=True)
        return path
    gif = os.path.splitext(path)[0] + ".gif"
    if path.lower().endswith(".mp4"):
        log(f"ffmpeg not found: writing {gif} instead of an mp4 (install ffmpeg, e.g. apt-get install ffmpeg, "
            "for mp4)")
    images = [Image.fromarray(f).quantize(colors=128) for f in frames]
    images[0].save(gif, save_all=True, append_images=images[1:], duration=int(round(1000 / fps)), loop=0)
    return gif


def _render_model(env):
    """A model for drawing only: a copy of the simulated one (the stairs lanes are boxes on a plane,
    cheap to draw even with software GL), with a brighter headlight."""
    import copy
    m = copy.deepcopy(env.model)
    m.vis.headlight.ambient[:] = 0.35
    m.vis.headlight.diffuse[:] = 0.6
    return m


def render_video(path: str, ckpt_path: str, policy=None, seed: int = 0, max_time_s: float = 30.0,
                 width: int = 400, height: int = 300, overrides=(), log=print) -> str:
    """Render one robot on each of VIDEO_LANES side by side, offscreen; returns the file written."""
    os.environ.setdefault("MUJOCO_GL", "egl")  # before mujoco is first imported
    try:
        import mujoco  # imports the MUJOCO_GL backend: a missing GL library fails here
    except (ImportError, AttributeError, OSError, RuntimeError) as e:
        raise EvalError(_GL_HELP.format(gl=os.environ.get("MUJOCO_GL"), err=f"{type(e).__name__}: {e}")) from None
    from evaluate import choose_policy, load_agent, run_stairs
    cfg, agent, ckpt = load_agent(ckpt_path)
    policy = choose_policy(agent, policy)
    frames, renderers, datas, cams = [], [], [], []
    fps_every = 4  # 12.5 frames/s at the 50 Hz policy: software GL renders ~0.1 s a frame

    def on_step(env, running):
        if not renderers:
            model = _render_model(env)
            try:
                renderers.append(mujoco.Renderer(model, height, width))
            except Exception as e:  # noqa: BLE001 - every GL failure means the same to the user
                raise EvalError(_GL_HELP.format(gl=os.environ.get("MUJOCO_GL"), err=str(e).splitlines()[0])) \
                    from None
            for i in range(env.num_envs):
                datas.append(mujoco.MjData(model))
                cam = mujoco.MjvCamera()
                cam.distance, cam.azimuth, cam.elevation = 3.0, 60.0, -15.0  # from the side, ahead
                cams.append(cam)
        on_step.count = getattr(on_step, "count", 0) + 1
        if on_step.count % fps_every:
            return
        model = renderers[0].model
        row = []
        for i, (d, cam) in enumerate(zip(datas, cams)):
            state = env.batch.get_data(i)
            d.qpos[:], d.qvel[:] = state.qpos, state.qvel
            mujoco.mj_kinematics(model, d)
            cam.lookat[:] = d.qpos[:3]
            renderers[0].update_scene(d, camera=cam)
            row.append(renderers[0].render())
        frames.append(np.concatenate(row, axis=1))

    run_stairs(agent, policy, ckpt, cfg["env"], VIDEO_LANES, 1, PROTOCOL["command_vx_m_s"], seed,
               overrides=overrides, max_time_s=max_time_s, on_step=on_step)
    if not frames:
        raise EvalError("no frames rendered: every robot's episode ended in its first step")
    dt = cfg["env"]["sim"]["dt"] * cfg["env"]["sim"]["decimation"]
    out = _write_frames(path, frames, 1.0 / (fps_every * dt), log)
    log(f"wrote {out}: {len(frames)} frames, lanes " + ", ".join(
        f"{100 * ln['tread']:.0f}x{100 * ln['riser']:.0f} cm x{ln['num_steps']}" for ln in VIDEO_LANES))
    return out


def view(ckpt_path: str, policy=None, seed: int = 0, overrides=()) -> None:
    """Interactive mujoco.viewer on one robot climbing the 32 x 16 cm lane, in real time, episode
    after episode until the window is closed."""
    if sys.platform.startswith("linux") and not (os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY")):
        # checked here because GLFW's failure inside the viewer exits the process
        raise EvalError("--view needs a display (DISPLAY is not set); use --video FILE.mp4 to render offscreen")
    import mujoco
    import mujoco.viewer
    from evaluate import choose_policy, load_agent, make_actor, make_env, scene_env_cfg
    cfg, agent, ckpt = load_agent(ckpt_path)
    policy = choose_policy(agent, policy)
    c = scene_env_cfg(cfg["env"], [VIDEO_LANES[0]], PROTOCOL["command_vx_m_s"], 60.0, overrides=overrides)
    env = make_env(c, 1, seed, ckpt)
    act = make_actor(agent, policy)
    obs = env.reset()
    d = mujoco.MjData(env.model)
    env.batch.get_data(0, d)
    mujoco.mj_forward(env.model, d)
    try:
        handle = mujoco.viewer.launch_passive(env.model, d)
    except Exception as e:  # noqa: BLE001 - no display, no GLFW: one message
        raise EvalError(f"--view needs a display and GLFW ({type(e).__name__}: {e}); use --video offscreen") from None
    with handle as viewer:
        while viewer.is_running():
            t0 = time.time()
            obs, _, _, _ = env.step(act(obs))
            env.batch.get_data(0, d)
            mujoco.mj_forward(env.model, d)
            viewer.sync()
            time.sleep(max(0.0, env.dt - (time.time() - t0)))
