"""Draw the README figures from a real plan (OpenCV only, no plotting stack).

    python docs/make_figures.py            # writes docs/plan_phi1_n9.png, docs/plan_phi2_n16.png
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from covphoto import Coverage, GaussianMixture, Region, grid_configuration, plan, random_configuration

PX = 520  # map size in pixels
PAD = 30


def to_px(P: np.ndarray, region: Region) -> np.ndarray:
    xmin, ymin, xmax, ymax = region.bounds
    s = PX / max(xmax - xmin, ymax - ymin)
    return np.c_[PAD + (P[:, 0] - xmin) * s, PAD + PX - (P[:, 1] - ymin) * s]


def panel(cov: Coverage, P: np.ndarray, title: str, traj: np.ndarray | None = None) -> np.ndarray:
    region = cov.region
    xmin, ymin, xmax, ymax = region.bounds
    xs = np.linspace(xmin, xmax, PX)
    ys = np.linspace(ymax, ymin, PX)
    X, Y = np.meshgrid(xs, ys)
    phi = cov.density(np.c_[X.ravel(), Y.ravel()]).reshape(PX, PX)
    heat = cv2.applyColorMap((255 * phi / phi.max()).astype(np.uint8), cv2.COLORMAP_VIRIDIS)
    img = np.full((PX + 2 * PAD + 40, PX + 2 * PAD, 3), 255, np.uint8)
    img[PAD:PAD + PX, PAD:PAD + PX] = (0.55 * heat + 0.45 * 255).astype(np.uint8)
    s = PX / max(xmax - xmin, ymax - ymin)
    for pair, V in cov.cells(P).items():
        cv2.polylines(img, [to_px(V, region).astype(np.int32)], True, (60, 60, 60), 1, cv2.LINE_AA)
    if traj is not None:
        for i in range(traj.shape[1]):
            cv2.polylines(img, [to_px(traj[:, i], region).astype(np.int32)], False, (0, 140, 255), 1, cv2.LINE_AA)
    for p in to_px(P, region):
        cv2.circle(img, tuple(int(v) for v in p), int(cov.radius * s), (200, 80, 0), 1, cv2.LINE_AA)
        cv2.circle(img, tuple(int(v) for v in p), 5, (0, 0, 200), -1, cv2.LINE_AA)
    ev = cov.evaluate(P)
    cv2.putText(img, f"{title}:  H_h = {ev.H_h:.4f}   H_g = {ev.H_g:.4f}", (PAD, PX + 2 * PAD + 10),
                cv2.FONT_HERSHEY_SIMPLEX, 0.5, (0, 0, 0), 1, cv2.LINE_AA)
    return img


def figure(name: str, n: int, out: Path) -> None:
    region = Region.rectangle(0, 0, 1.5, 1.5)
    cov = Coverage(region, GaussianMixture.preset(name), 0.5)
    P0 = random_configuration(region, n, seed=1)
    res = plan(cov, P0, "refined")
    panels = [panel(cov, P0, "random start"), panel(cov, grid_configuration(region, n), "uniform grid"),
              panel(cov, res.final, "coverage (refined)", traj=res.positions)]
    cv2.imwrite(str(out), np.hstack(panels))
    print(f"wrote {out}")


if __name__ == "__main__":
    here = Path(__file__).parent
    figure("phi1", 9, here / "plan_phi1_n9.png")
    figure("phi2", 16, here / "plan_phi2_n16.png")
