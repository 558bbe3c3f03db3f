"""Numerics over a very long mission: 10^6 filter steps in float64 and float32 side by side.

    python experiments/numerics.py                    # 10^6 steps (28 h of mission at 10 Hz)
    python experiments/numerics.py --steps 100000

A vehicle circles a field of 12 landmarks for the whole mission (noisy IMU, compass, DVL,
range/bearing returns with known identities, so that what is measured is arithmetic, not
association). The filter runs in chunks (the belief carried from one chunk to the next, one
compiled program per dtype); after every chunk the full covariance of the active state is
checked in float64 numpy: smallest eigenvalue, condition number, asymmetry
``max|P - P'| / max|P|``; the float32 pose is compared with the float64 one relative to the
float64 standard deviations; every output is checked to be finite.

Writes experiments/results/numerics.json and numerics.png and prints a summary.
"""

from __future__ import annotations

import json
import time
from pathlib import Path

import common
import jax
import jax.numpy as jnp
import numpy as np

from jaxslam import contracts, ekf
from jaxslam.argtypes import count

DT, YAW_RATE, SPEED = 0.1, 0.1, 1.0  # a 10 m radius circle, 63 s a lap
N_LANDMARKS, M = 12, 4
SIGMA = dict(gyro=0.001, accel=0.002, compass=np.deg2rad(1.0), dvl=0.02, r=0.5, b=np.deg2rad(1))


def landmark_field(seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    angle = np.linspace(0, 2 * np.pi, N_LANDMARKS, endpoint=False) + rng.uniform(-0.2, 0.2, 12)
    radius = rng.uniform(4.0, 16.0, N_LANDMARKS)
    return np.column_stack([radius * np.cos(angle), radius * np.sin(angle)])


def chunk_inputs(
    k0: int, steps: int, landmarks: np.ndarray, rng
) -> tuple[ekf.StepInputs, np.ndarray]:
    """Steps ``k0 .. k0 + steps - 1`` of the circling mission: (inputs, true [x, y, phi])."""
    k = np.arange(k0, k0 + steps) + 1  # pose after step k
    phi = YAW_RATE * DT * k
    # Eq. (2) with zero acceleration: x(k) = sum_j dt R(phi_j) v, closed form on the circle
    half = 0.5 * YAW_RATE * DT
    chord = SPEED * DT * np.sin(half * k) / np.sin(half)  # |sum of k unit steps| x dt v
    mid = half * (k - 1)
    xy = np.column_stack([chord * np.cos(mid), chord * np.sin(mid)])
    control = np.column_stack(
        [
            SIGMA["accel"] * rng.standard_normal(steps),
            SIGMA["accel"] * rng.standard_normal(steps),
            YAW_RATE + SIGMA["gyro"] * rng.standard_normal(steps),
        ]
    )
    compass_on = k % 5 == 0
    dvl_on = k % 2 == 0
    compass = np.angle(np.exp(1j * (phi + SIGMA["compass"] * rng.standard_normal(steps))))
    dvl = np.array([SPEED, 0.0]) + SIGMA["dvl"] * rng.standard_normal((steps, 2))
    d = landmarks[None, :, :] - xy[:, None, :]
    rng_true = np.hypot(d[..., 0], d[..., 1])
    bearing_true = np.angle(np.exp(1j * (np.arctan2(d[..., 1], d[..., 0]) - phi[:, None])))
    visible = (rng_true < 20.0) & (np.abs(bearing_true) < np.pi / 3)
    visible &= rng.random(visible.shape) < 0.3  # a mechanical scan sees a few at a time
    order = np.argsort(np.where(visible, rng_true, np.inf), axis=1)[:, :M]
    take = np.take_along_axis(visible, order, axis=1)
    r = np.take_along_axis(rng_true, order, axis=1) + SIGMA["r"] * rng.standard_normal((steps, M))
    b = np.take_along_axis(bearing_true, order, axis=1)
    b = np.angle(np.exp(1j * (b + SIGMA["b"] * rng.standard_normal((steps, M)))))
    inputs = contracts.step_inputs(
        np.full(steps, DT),
        control,
        compass=compass,
        compass_count=compass_on,
        dvl=dvl,
        dvl_count=dvl_on,
        sonar=np.stack([r, b], axis=-1),
        sonar_valid=take,
        sonar_id=np.where(take, order, -1),
    )
    return inputs, np.column_stack([xy, phi])


def covariance_health(belief) -> dict:
    active = np.asarray(belief.active)
    n = belief.nav_dim + 2 * int(active.sum())  # slots fill in order: the active block leads
    p = np.asarray(belief.cov, np.float64)[:n, :n]
    scale = float(np.abs(p).max())
    eig = np.linalg.eigvalsh(0.5 * (p + p.T))
    return {
        "min_eig": float(eig[0]),
        "max_eig": float(eig[-1]),
        "cond": float(eig[-1] / eig[0]) if eig[0] > 0 else float("inf"),
        "asymmetry": float(np.abs(p - p.T).max() / scale),
    }


def run(steps: int, chunk: int, seed: int) -> dict:
    landmarks = landmark_field(seed)
    rng = np.random.default_rng(seed + 1)
    params = ekf.default_params(jnp.float64)._replace(tentative_window=jnp.asarray(0.0))
    std0 = np.array([0.1, 0.1, 0.01, 0.05, 0.05])
    pose0 = np.array([0.0, 0.0, 0.0, SPEED, 0.0])
    beliefs = {
        "float64": ekf.init_belief(pose0, std0, N_LANDMARKS, jnp.float64),
        "float32": ekf.init_belief(pose0, std0, N_LANDMARKS, jnp.float32),
    }
    rows = []
    seconds = {"float64": 0.0, "float32": 0.0}
    done = 0
    while done < steps:
        n = min(chunk, steps - done)
        inputs, truth = chunk_inputs(done, n, landmarks, rng)
        poses, covs, finite = {}, {}, {}
        for name, b in beliefs.items():
            t0 = time.perf_counter()
            final, out = ekf.run_filter(params, b, inputs, association="known")
            jax.block_until_ready(out)
            seconds[name] += time.perf_counter() - t0
            beliefs[name] = final
            poses[name] = np.asarray(out.pose, np.float64)
            covs[name] = np.asarray(out.pose_cov, np.float64)
            finite[name] = bool(
                all(np.all(np.isfinite(np.asarray(x))) for x in jax.tree.leaves((final, out)))
            )
        e = poses["float64"][:, :3] - truth
        e[:, 2] = np.angle(np.exp(1j * e[:, 2]))
        c = covs["float64"][:, :3, :3]
        nees = np.einsum("ti,tij,tj->t", e, np.linalg.inv(c), e)
        sd = np.sqrt(np.diagonal(covs["float64"], axis1=1, axis2=2))
        diff = poses["float32"] - poses["float64"]
        diff[:, 2] = np.angle(np.exp(1j * diff[:, 2]))
        row = {
            "step": done + n,
            "t": float((done + n) * DT),
            "nees_mean": float(np.mean(nees)),
            "position_error_max": float(np.max(np.hypot(e[:, 0], e[:, 1]))),
            "f32_minus_f64_over_sd_max": float(np.max(np.abs(diff) / sd)),
            "f32_minus_f64_position_max": float(np.max(np.hypot(diff[:, 0], diff[:, 1]))),
        }
        for name, b in beliefs.items():
            row[name] = {
                **covariance_health(b),
                "status": int(b.status),
                "failed_updates": int(b.counts.failed_updates),
                "finite": finite[name],
            }
        rows.append(row)
        done += n
        print(
            f"  {done}/{steps} steps: min eig f64 {row['float64']['min_eig']:.2e} "
            f"f32 {row['float32']['min_eig']:.2e}, cond f64 {row['float64']['cond']:.2e}, "
            f"|f32 - f64| <= {row['f32_minus_f64_over_sd_max']:.3f} sd",
            flush=True,
        )
    return {"steps": steps, "chunk": chunk, "seed": seed, "seconds": seconds, "rows": rows}


def summary(res: dict) -> dict:
    rows = res["rows"]
    out = {"steps": res["steps"], "mission_hours": res["steps"] * DT / 3600.0}
    for name in ("float64", "float32"):
        out[name] = {
            "min_eig_min": min(r[name]["min_eig"] for r in rows),
            "cond_max": max(r[name]["cond"] for r in rows),
            "asymmetry_max": max(r[name]["asymmetry"] for r in rows),
            "final_status": rows[-1][name]["status"],
            "failed_updates": rows[-1][name]["failed_updates"],
            "always_finite": all(r[name]["finite"] for r in rows),
            "seconds": res["seconds"][name],
            "us_per_step": 1e6 * res["seconds"][name] / res["steps"],
        }
    out["f32_minus_f64_over_sd_max"] = max(r["f32_minus_f64_over_sd_max"] for r in rows)
    out["f32_minus_f64_position_max_m"] = max(r["f32_minus_f64_position_max"] for r in rows)
    out["nees_mean"] = float(np.mean([r["nees_mean"] for r in rows]))
    out["position_error_max_m"] = max(r["position_error_max"] for r in rows)
    return out


def figure(res: dict, path: Path) -> None:
    plt = common.pyplot()
    rows = res["rows"]
    hours = np.array([r["t"] for r in rows]) / 3600.0
    fig, axes = plt.subplots(1, 3, figsize=(14, 3.8))
    for name, style in (("float64", "-"), ("float32", "--")):
        axes[0].semilogy(hours, [r[name]["min_eig"] for r in rows], style, label=name)
        axes[1].semilogy(hours, [r[name]["cond"] for r in rows], style, label=name)
    axes[0].set_title("smallest eigenvalue of P")
    axes[1].set_title("condition number of P")
    axes[2].plot(hours, [r["f32_minus_f64_over_sd_max"] for r in rows])
    axes[2].set_title("max |pose f32 - f64| / sd (per chunk)")
    for ax in axes:
        ax.set_xlabel("mission time [h]")
    axes[0].legend()
    axes[1].legend()
    common.save_figure(fig, path, dpi=110)


def main(argv=None) -> None:
    ap = common.parser(__doc__)
    ap.add_argument("--steps", type=count(1), default=1_000_000, help="filter steps")
    ap.add_argument("--chunk", type=count(1), default=50_000, help="steps between checks")
    common.add_seed(ap)
    common.add_out(ap, common.RESULTS / "numerics.json", "results file (the figure beside it)")
    args = ap.parse_args(argv)
    common.enable_x64()
    res = run(args.steps, args.chunk, args.seed)
    out = Path(args.out)
    result = {"summary": summary(res), **res}
    common.write_json(out, result, indent=1)
    figure(res, out.with_suffix(".png"))
    print(json.dumps(result["summary"], indent=1))


if __name__ == "__main__":
    main()
