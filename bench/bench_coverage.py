"""Benchmark: ``Coverage.evaluate`` against a brute-force second-order partition.

Baseline (run in the same process): every point of a 300 x 300 grid over Q's bounding
box, its distance to every agent, the two smallest (``np.argpartition``), then the
same sums.  Both are scored against a 1500 x 1500 brute-force reference.

    python bench/bench_coverage.py            # the table for the README
    python bench/bench_coverage.py --quick    # fewer repeats, no n = 200 reference
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from covphoto import Coverage, GaussianMixture, Region, random_configuration
from covphoto.cost import sensor_h


def brute(region: Region, phi: GaussianMixture, r: float, P: np.ndarray, G: int) -> tuple[float, float]:
    """Brute-force H_h, H_g on a G x G midpoint grid, in row blocks to bound memory."""
    xmin, ymin, xmax, ymax = region.bounds
    hx, hy = (xmax - xmin) / G, (ymax - ymin) / G
    xs = xmin + (np.arange(G) + 0.5) * hx
    block = max(1, 2_000_000 // (G * len(P)))
    Hh = Hg = 0.0
    for start in range(0, G, block):
        ys = ymin + (np.arange(start, min(G, start + block)) + 0.5) * hy
        X, Y = np.meshgrid(xs, ys)
        Q = np.c_[X.ravel(), Y.ravel()]
        d2 = ((Q[:, None, :] - P[None, :, :]) ** 2).sum(-1)
        two = np.sqrt(np.partition(d2, 1, axis=1)[:, :2])
        w = phi(Q) * hx * hy
        Hh += float(w @ sensor_h(two[:, 0], two[:, 1], r, region.diameter))
        Hg += float(w @ (two[:, 0] ** 2 + two[:, 1] ** 2))
    return Hh, Hg


def timeit(fn, repeat: int) -> float:
    best = np.inf
    for _ in range(repeat):
        t = time.perf_counter()
        fn()
        best = min(best, time.perf_counter() - t)
    return best


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--density", default="phi2")
    args = ap.parse_args()
    region = Region.rectangle(0, 0, 1.5, 1.5)
    phi = GaussianMixture.preset(args.density)
    cov = Coverage(region, phi, 0.5)
    repeat = 3 if args.quick else 7
    print(f"density {args.density}, r = 0.5 m, 1.5 m square; Coverage resolution {cov.resolution} "
          f"({len(cov.nodes)} nodes); best of {repeat}")
    head = f"{'n':>5} {'covphoto ms':>12} {'brute300 ms':>12} {'speed-up':>9} {'covphoto err H_h / H_g':>24} {'brute300 err H_h / H_g':>24}"
    print(head)
    print("-" * len(head))
    rows = []
    for n in (9, 16, 20, 50, 100, 200):
        P = random_configuration(region, n, seed=n)
        t_cov = timeit(lambda: cov.evaluate(P), repeat)
        t_bf = timeit(lambda: brute(region, phi, 0.5, P, 300), max(1, repeat // 2))
        ev = cov.evaluate(P)
        b = brute(region, phi, 0.5, P, 300)
        if args.quick and n > 50:
            err_c = err_b = "(skipped)"
        else:
            ref = brute(region, phi, 0.5, P, 1500)
            err_c = f"{100 * (ev.H_h / ref[0] - 1):+.3f}% / {100 * (ev.H_g / ref[1] - 1):+.4f}%"
            err_b = f"{100 * (b[0] / ref[0] - 1):+.3f}% / {100 * (b[1] / ref[1] - 1):+.4f}%"
        rows.append((n, t_cov))
        print(f"{n:>5} {1e3 * t_cov:>12.2f} {1e3 * t_bf:>12.1f} {t_bf / t_cov:>8.1f}x {err_c:>24} {err_b:>24}", flush=True)
    (n0, t0), (n1, t1) = rows[0], rows[-1]
    print(f"\ngrowth of covphoto from n = {n0} to n = {n1}: time x{t1 / t0:.2f} for agents x{n1 / n0:.1f}")


if __name__ == "__main__":
    main()
