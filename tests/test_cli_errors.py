"""Bad input to train.py, evaluate.py and student_gap.py: one line naming the problem, exit code 2, before any work,
nothing left behind. Two cases run as subprocesses (the command line itself), the others call main() in this process."""
import os
import subprocess
import sys
from concurrent.futures import ThreadPoolExecutor

import pytest

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, ROOT)
import evaluate  # noqa: E402
import student_gap  # noqa: E402
import train  # noqa: E402

MAINS = {"train.py": train.main, "evaluate.py": evaluate.main, "student_gap.py": student_gap.main}
TINY = ["--num-envs", "8", "--no-progress", "--schedule", "paper", "--set", "env.sim.nthread=1",
        "--set", "runner.torch_threads=1", "--set", "algorithm.num_steps=4"]


def run(script, *args):
    return subprocess.run([sys.executable, os.path.join(ROOT, script), *args], capture_output=True, text=True,
                          timeout=300, cwd=ROOT, env=dict(os.environ, OMP_NUM_THREADS="1"))


@pytest.fixture(scope="module")
def full_ckpt(tmp_path_factory):
    d = str(tmp_path_factory.mktemp("full") / "run")
    assert train.main([*TINY, "--iterations", "1", "--run-dir", d]) == 0
    return os.path.join(d, "checkpoints", "last.pt")


def cases(tmp, ckpt):
    a_file = os.path.join(tmp, "a_file")
    with open(a_file, "w") as f:
        f.write("not a folder")
    fresh = os.path.join(tmp, "fresh")
    return [  # (script, args, the line's text, a path that must not exist afterwards)
        ("train.py", [*TINY, "--set", "algorithm.tau=abc", "--run-dir", fresh], "algorithm.tau='abc': expected a number"),
        ("train.py", [*TINY, "--set", "algorithm.tau=1.5", "--run-dir", fresh], "algorithm.tau=1.5: must lie in [0.0, 1.0]"),
        ("train.py", [*TINY, "--set", "runner.num_envs=1.5", "--run-dir", fresh], "runner.num_envs=1.5: expected an integer"),
        ("train.py", [*TINY, "--set", "env.episode_length_s=abc", "--run-dir", fresh],
         "env.episode_length_s='abc': expected a number"),
        *[("train.py", [*TINY, "--set", f"env.init.fallen_prob={v}", "--run-dir", fresh], line) for v, line in (
            ("-0.1", "env.init.fallen_prob=-0.1: must lie in [0.0, 1.0]"),
            ("1.5", "env.init.fallen_prob=1.5: must lie in [0.0, 1.0]"),
            ("abc", "env.init.fallen_prob='abc': expected a number"))],
        ("train.py", [*TINY, "--set", "env.init.fallen_states=[front,sideways]", "--run-dir", fresh],
         "env.init.fallen_states=['front', 'sideways']: expected a non-empty list of front, back, left, right, upside_down"),
        ("train.py", [*TINY, "--iterations", "0", "--run-dir", fresh], "--iterations must be a positive integer, got 0"),
        ("train.py", [*TINY, "--iterations", "1", "--run-dir", os.path.join(a_file, "run")], "a_file is a file, not a folder"),
        ("train.py", ["--plot", os.path.dirname(os.path.dirname(ckpt)), "--out", os.path.join(a_file, "c.png")],
         "a_file is a file, not a folder"),
        ("train.py", ["--resume", ckpt, "--wm", "mlp", "--iterations", "2", "--no-progress", "--run-dir", fresh],
         "--resume: the checkpoint has algorithm.world_model='res', this run 'mlp'"),
        ("evaluate.py", [ckpt, "--quick", "--out", os.path.join(a_file, "out")], "a_file is a file, not a folder"),
        ("evaluate.py", [os.path.dirname(ckpt), "--quick", "--out", fresh], "is a folder, not a checkpoint file"),
        ("student_gap.py", [ckpt, "--agents", "0", "--out", fresh], "--agents must be >= 1, got 0"),
        ("student_gap.py", [ckpt, "--tread", "2", "--out", fresh], "--tread must be in [0.2, 0.6] m, got 2.0"),
        ("student_gap.py", [ckpt, "--out", os.path.join(a_file, "out")], "a_file is a file, not a folder"),
        ("evaluate.py", [ckpt, "--quick", "--set", "env.episode_length_s=abc", "--out", fresh],
         "env.episode_length_s='abc': expected a number"),
    ]


def test_bad_input_is_one_line_exit_2_and_leaves_nothing(tmp_path, full_ckpt, capsys):
    todo = cases(str(tmp_path), full_ckpt)
    by_cli = [todo[0], todo[-1]]                                   # one of each script through a real process
    with ThreadPoolExecutor(max_workers=2) as pool:
        procs = list(pool.map(lambda c: run(c[0], *c[1]), by_cli))
    results = [(c, p.returncode, p.stderr) for c, p in zip(by_cli, procs)]
    capsys.readouterr()
    for c in todo[1:-1]:
        code = MAINS[c[0]](list(c[1]))
        results.append((c, code, capsys.readouterr().err))
    for (script, args, needle), code, err in results:
        lines = err.strip().splitlines()
        assert code == 2 and len(lines) == 1 and needle in lines[0], (script, args, err[-1500:])
    assert not os.path.exists(tmp_path / "fresh")                  # no run folder, no output folder
