"""How much of a batch of complete trajectories two workers spend idle, by the split's rule.

Run (from the repository root; a few seconds, no env needed)::

    python benchmarks/tail_model.py

A model, not a measurement: episode lengths are drawn from a gamma distribution (shape 2,
clipped to [5, 500], Walker2d-v5's horizon) with the mean given, steps take one unit of time on
either worker, and nothing else costs anything. For each rule it prints the idle share
(core time not spent on a step that the batch keeps, over all core time) averaged over many
batches, for Table 1's Walker2d batch sizes (|M| = 500 for HAPG's inner batches, 5000 for its
large ones and REINFORCE's). The rules:

* hapg's: each worker runs complete trajectories of its own stream until it has n/2 steps;
  the batch is both shares (deterministic).
* one stream: trajectories 0, 1, 2, … of one stream, handed to whichever worker is free; the
  batch is the shortest prefix with n steps, and a trajectory started past it is thrown
  away when the prefix is complete (deterministic too, and independent of the worker count).
* stealing: hapg's shares, but a worker done with its own share runs the other stream's next
  trajectories, kept if that share turns out to need them (deterministic).

No rule gets far below the first, which is why the README calls the tail part of the batch's
definition rather than of hapg's sampler.
"""

from __future__ import annotations

import numpy as np

HORIZON = 500


def lengths(rng: np.random.Generator, k: int, mean: float) -> np.ndarray:
    drawn = rng.gamma(2.0, mean / 2.0, size=k).astype(int)
    return np.clip(drawn, 5, HORIZON)


def own_shares(rng: np.random.Generator, n: int, mean: float) -> tuple[float, float]:
    """(idle core time, kept steps) for hapg's rule."""
    totals = []
    for _ in range(2):
        steps = 0
        while steps < n // 2:
            steps += int(lengths(rng, 1, mean)[0])
        totals.append(steps)
    return 2 * max(totals) - sum(totals), sum(totals)


def one_stream(rng: np.random.Generator, n: int, mean: float) -> tuple[float, float]:
    stream = lengths(rng, int(3 * n / mean) + 50, mean)
    kept = int(np.searchsorted(np.cumsum(stream), n)) + 1  # trajectories 0 .. kept − 1
    free = [0.0, 0.0]
    done: dict[int, float] = {}
    next_index = 0
    while True:
        worker = int(np.argmin(free))
        now = free[worker]
        if next_index >= kept and all(done[i] <= now for i in range(kept)):
            break
        done[next_index] = now + stream[next_index]
        free[worker] = done[next_index]
        next_index += 1
    end = max(done[i] for i in range(kept))
    useful = float(stream[:kept].sum())
    return 2 * end - useful, useful


def stealing(rng: np.random.Generator, n: int, mean: float) -> tuple[float, float]:
    share = n // 2
    streams = [lengths(rng, int(3 * n / mean) + 50, mean) for _ in range(2)]
    needed = [int(np.searchsorted(np.cumsum(s), share)) + 1 for s in streams]
    claimed = [0, 0]
    done: list[dict[int, float]] = [{}, {}]
    free = [0.0, 0.0]

    def complete(s: int, now: float) -> bool:
        return all(done[s].get(i, np.inf) <= now for i in range(needed[s]))

    def still_needed(s: int, i: int, now: float) -> bool:
        # False once the finished trajectories before i already fill the share.
        steps = 0
        for j in range(i):
            if done[s].get(j, np.inf) > now:
                return True  # not known yet: run it
            steps += int(streams[s][j])
        return steps < share

    while True:
        worker = int(np.argmin(free))
        now = free[worker]
        if complete(0, now) and complete(1, now):
            break
        for s in (worker, 1 - worker):  # its own stream first
            if not complete(s, now) and still_needed(s, claimed[s], now):
                i = claimed[s]
                claimed[s] += 1
                done[s][i] = free[worker] = now + streams[s][i]
                break
        else:  # nothing to start: wait for the next trajectory to finish
            later = [t for d in done for t in d.values() if t > now]
            free[worker] = min(later) if later else now + 1.0
    end = max(max(done[s][i] for i in range(needed[s])) for s in range(2))
    useful = float(sum(streams[s][: needed[s]].sum() for s in range(2)))
    return 2 * end - useful, useful


def main() -> None:
    rng = np.random.default_rng(0)
    rules = {"hapg's shares": own_shares, "one stream": one_stream, "stealing": stealing}
    print("idle share of the core time, two workers (mean over 1000 batches)")
    print("mean episode | batch | " + " | ".join(rules))
    for mean in (20, 100, 170, 250):
        for n in (500, 5000):
            cells = []
            for rule in rules.values():
                idle, useful = np.array([rule(rng, n, mean) for _ in range(1000)]).T
                cells.append(f"{100 * idle.sum() / (idle.sum() + useful.sum()):5.1f} %")
            print(f"{mean:12d} | {n:5d} | " + " | ".join(cells))


if __name__ == "__main__":
    main()
