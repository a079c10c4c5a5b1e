"""Fit the server's confidence calibration from `ascore eval --json` output on held-out frames.

confidence = sigmoid(a + b ln(inliers) + c inlier_ratio) estimates P(pose within 10 cm and 5 deg). The fit is a
logistic regression (Newton's method, small L2 penalty) on every other frame; the remaining frames check it
(Brier score against the constant base rate, and a reliability table). Prints the coefficients as the TOML
`[confidence]` table the server reads, and as the constants of `config::DEFAULT_CONFIDENCE`.

    python benches/fit_confidence.py eval.json
"""

from __future__ import annotations

import json
import math
import sys

import numpy as np


def features(frames: list[dict]) -> np.ndarray:
    return np.array([[1.0, math.log(max(f["inliers"], 1)), f["inlier_ratio"]] for f in frames])


def labels(frames: list[dict]) -> np.ndarray:
    def correct(f: dict) -> bool:
        return bool(f["localized"]) and f["translation_cm"] < 10.0 and f["rotation_deg"] < 5.0

    return np.array([1.0 if correct(f) else 0.0 for f in frames])


def fit(x: np.ndarray, y: np.ndarray, l2: float = 1e-2, iterations: int = 100) -> np.ndarray:
    w = np.zeros(x.shape[1])
    for _ in range(iterations):
        p = 1.0 / (1.0 + np.exp(-x @ w))
        gradient = x.T @ (p - y) + l2 * w
        hessian = (x.T * (p * (1 - p))) @ x + l2 * np.eye(x.shape[1])
        step = np.linalg.solve(hessian, gradient)
        w -= step
        if np.abs(step).max() < 1e-10:
            break
    return w


def main() -> None:
    with open(sys.argv[1]) as file:
        report = json.load(file)
    frames = [f for f in report["frames"] if f.get("error") is None]
    train, check = frames[0::2], frames[1::2]
    w = fit(features(train), labels(train))
    p = 1.0 / (1.0 + np.exp(-features(check) @ w))
    y = labels(check)
    base = labels(train).mean()
    print(f"frames: {len(train)} fit, {len(check)} check; correct (10 cm / 5 deg): {labels(frames).mean():.1%}")
    print(
        f"Brier score on the check frames: {np.mean((p - y) ** 2):.4f} (constant base rate: {np.mean((base - y) ** 2):.4f})"
    )
    print("reliability on the check frames (predicted bin: frames, mean predicted, observed):")
    for low, high in [
        (0, 0.1),
        (0.1, 0.3),
        (0.3, 0.5),
        (0.5, 0.7),
        (0.7, 0.9),
        (0.9, 1.01),
    ]:
        mask = (p >= low) & (p < high)
        if mask.any():
            print(f"  [{low:.1f}, {min(high, 1):.1f}): {mask.sum():3d}, {p[mask].mean():.3f}, {y[mask].mean():.3f}")
    print("\n[confidence]")
    print(f"intercept = {w[0]:.4f}\nper_log_inlier = {w[1]:.4f}\nper_inlier_ratio = {w[2]:.4f}")


if __name__ == "__main__":
    main()
