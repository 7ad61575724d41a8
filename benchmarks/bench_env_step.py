"""The continuous cart-pole's env.step against its own code at an earlier commit, side by side.

    python benchmarks/bench_env_step.py --against 4bd6fc9

Loads ``hapg/envs/cartpole.py`` as it was at ``--against`` (by ``git show``) beside today's,
checks that both give the same observations, rewards and ends bit for bit on random forces,
then times ``step`` of each in turn (the raw env, without Gymnasium's wrappers), 7 rounds
each, and prints the medians and the median of the per-round ratios.
"""

from __future__ import annotations

import argparse
import importlib.util
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent


def load_at(rev: str) -> type:
    source = subprocess.run(
        ["git", "-C", str(ROOT), "show", f"{rev}:hapg/envs/cartpole.py"],
        check=True, capture_output=True, text=True,
    ).stdout  # fmt: skip
    path = Path(tempfile.mkdtemp()) / "cartpole_at_rev.py"
    path.write_text(source)
    spec = importlib.util.spec_from_file_location("cartpole_at_rev", path)
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module.ContinuousCartPoleEnv


def same_bits(old: object, new: object, episodes: int = 2000) -> int:
    rng = np.random.default_rng(0)
    steps = 0
    for episode in range(episodes):
        a, _ = old.reset(seed=episode)  # type: ignore[attr-defined]
        b, _ = new.reset(seed=episode)  # type: ignore[attr-defined]
        assert np.array_equal(a, b)
        for _ in range(100):
            force = rng.normal(0.0, 8.0, size=1)
            ra, rb = old.step(force), new.step(force)  # type: ignore[attr-defined]
            steps += 1
            if not (np.array_equal(ra[0], rb[0]) and ra[1:4] == rb[1:4]):
                sys.exit(f"the two differ at step {steps}: {ra[:3]} against {rb[:3]}")
            if ra[2]:
                break
    return steps


def microseconds_per_step(env: object, steps: int = 20_000) -> float:
    env.reset(seed=1)  # type: ignore[attr-defined]
    force = np.array([1.0])
    started = time.perf_counter()
    for i in range(steps):
        if env.step(force)[2]:  # type: ignore[attr-defined]
            env.reset(seed=i)  # type: ignore[attr-defined]
    return (time.perf_counter() - started) / steps * 1e6


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--against", required=True, help="the commit to compare with")
    args = parser.parse_args()
    from hapg.envs.cartpole import ContinuousCartPoleEnv

    old, new = load_at(args.against)(), ContinuousCartPoleEnv()
    print(f"same bits over {same_bits(old, new)} steps")
    before, after = [], []
    for _ in range(7):
        before.append(microseconds_per_step(old))
        after.append(microseconds_per_step(new))
    ratio = np.median(np.array(before) / np.array(after))
    print(f"env.step at {args.against}: {np.median(before):.2f} µs; now: {np.median(after):.2f} µs; "
          f"median ratio {ratio:.2f}")  # fmt: skip


if __name__ == "__main__":
    main()
