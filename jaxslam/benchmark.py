"""Speed of jaxslam on this machine, against its compute floor and (given them) its peers, all
on the same missions in one run.

    jaxslam bench -- [--full]              # jaxslam alone, against the floor
    python experiments/bench.py [--full]   # the same with the peers (a source checkout)

Quick: N in {16, 64}, batch in {1, 64}; ``--full``: N in {16, 64, 256}, batch in
{1, 64, 256, 1024}. Measured, each as the median of repeats after a warm-up (compile
excluded, reported apart):
- jaxslam, one mission: steps/s; a batch of missions: mission-steps/s, with vmap and with
  lax.map (jaxslam.batching), float32 and float64; known association, M = 4 returns a step;
- the floor: FLOPs and bytes of one step of the sparse algorithm against this machine's matmul
  rate and copy bandwidth, both measured in the same run;
- the peers (:class:`Peers`; experiments/bench.py passes them): the tests' independent numpy
  float64 reference (tests/reference_ekf.py), one mission, and the same model vectorized over
  the batch in numpy (experiments/peers.py: batched_reference); a dense textbook numpy
  EKF-SLAM (experiments/peers.py: full Jacobians, O(n^3) updates); dynamax's
  extended_kalman_filter on the same model and data with known association, when dynamax is
  installed (the optional ``bench`` extra: ``pip install -e '.[bench]'``).
Writes OUT/bench-<machine>.json and prints a markdown table ("-" for a peer not run).
"""

from __future__ import annotations

import json
import platform
import socket
import statistics
import time
from collections.abc import Callable
from functools import partial
from pathlib import Path
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from jaxslam import batching
from jaxslam.argtypes import HelpFormatter, Parser, count
from jaxslam.contracts import StepInputs, step_inputs
from jaxslam.ekf import default_params, init_belief, run_filter
from jaxslam.outputs import write_text_atomic

M = 4


class Peers(NamedTuple):
    """The implementations jaxslam is timed against, each optional (``None``: not run):
    ``reference(x0, P0, dt, u, compass, compass_count, dvl, dvl_count, range, bearing, ids,
    valid, noise)`` one mission; ``dense(x0, P0, dt, u, z, valid, ids, q, r)`` one mission;
    ``dynamax(mission, n_landmarks, q, r_sonar, r_nav, dtype)`` a zero-argument callable to
    time, or None; ``batched_reference(batch, noise, capacity)`` a batch (``batch``: the
    arrays of :func:`stack`)."""

    reference: Callable | None = None
    dense: Callable | None = None
    dynamax: Callable | None = None
    batched_reference: Callable | None = None


NO_PEERS = Peers()


def bench_mission(n_landmarks: int, steps: int, seed: int = 0) -> dict:
    """A vehicle circling a ring of landmarks, M returns a step in round robin (known ids)."""
    rng = np.random.default_rng(seed)
    dt = 0.1
    w = 2 * np.pi / (steps * dt)
    pose = np.array([20.0, 0.0, np.pi / 2, 20.0 * w, 0.0])
    ang = np.linspace(0, 2 * np.pi, n_landmarks, endpoint=False)
    lms = np.stack([30 * np.cos(ang), 30 * np.sin(ang)], axis=1)
    poses, z, ids = [], np.zeros((steps, M, 2)), np.zeros((steps, M), np.int64)
    for k in range(steps):
        x, y, phi, vx, _ = pose
        pose = np.array([x + vx * dt * np.cos(phi), y + vx * dt * np.sin(phi), phi + w * dt, vx, 0])
        poses.append(pose)
        for m in range(M):
            j = (k * M + m) % n_landmarks
            d = lms[j] - pose[:2]
            z[k, m] = [
                np.hypot(*d) + 0.1 * rng.standard_normal(),
                np.arctan2(d[1], d[0]) - pose[2] + 0.005 * rng.standard_normal(),
            ]
            ids[k, m] = j
    z[..., 1] = (z[..., 1] + np.pi) % (2 * np.pi) - np.pi
    poses = np.array(poses)
    u = np.zeros((steps, 3))
    u[:, 2] = w
    return dict(
        x0=np.array([20.0, 0.0, np.pi / 2, 20.0 * w, 0.0]),
        P0=np.diag([0.1, 0.1, 0.01, 0.05, 0.05]) ** 2,
        dt=np.full(steps, dt),
        u=u + 0.001 * rng.standard_normal((steps, 3)),
        compass=poses[:, 2] + 0.01 * rng.standard_normal(steps),
        compass_count=(np.arange(steps) % 2 == 0).astype(np.int64),
        dvl=poses[:, 3:5] + 0.01 * rng.standard_normal((steps, 2)),
        dvl_count=(np.arange(steps) % 5 == 0).astype(np.int64),
        z=z,
        ids=ids,
    )


def to_inputs(ms: dict, dtype) -> StepInputs:
    """The benchmark mission as the filter's inputs in ``dtype``."""
    return step_inputs(
        jnp.asarray(ms["dt"], dtype),
        ms["u"],
        compass=ms["compass"],
        compass_count=ms["compass_count"],
        dvl=ms["dvl"],
        dvl_count=ms["dvl_count"],
        sonar=ms["z"],
        sonar_id=ms["ids"],
    )


def timed(fn, repeats: int) -> tuple[float, float]:
    """(first call seconds, median of ``repeats`` later calls)."""
    t0 = time.perf_counter()
    jax.block_until_ready(fn())
    first = time.perf_counter() - t0
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        jax.block_until_ready(fn())
        times.append(time.perf_counter() - t0)
    return first, statistics.median(times)


def machine_name() -> str:
    """Host, CPU, devices and JAX version, for the benchmark's table."""
    cpu = platform.processor() or platform.machine()
    host = platform.node() or socket.gethostname()
    devices = f"{jax.device_count()} {jax.default_backend()} device(s)"
    return f"{host} ({cpu}, {devices}, {jax.devices()[0].device_kind}, jax {jax.__version__})"


def copy_bandwidth() -> float:
    """Bytes/s of a large array copy (read + write), numpy."""
    a = np.ones(2**25)
    b = np.empty_like(a)
    times = []
    for _ in range(5):
        t0 = time.perf_counter()
        np.copyto(b, a)
        times.append(time.perf_counter() - t0)
    return 2 * a.nbytes / min(times)


def matmul_rate(dtype) -> float:
    """FLOP/s of a large jitted matmul in ``dtype`` on this machine."""
    a = jnp.ones((1024, 1024), dtype)
    f = jax.jit(lambda x: x @ x)
    _, med = timed(lambda: f(a), 5)
    return 2 * 1024**3 / med


def step_cost(n_landmarks: int, itemsize: int, ms: dict) -> tuple[float, float]:
    """(FLOPs, bytes) of one step of the sparse algorithm: each update with R rows costs
    2 R n^2 (the thin-factor product) + 2 n^2 (the symmetric write) flops and reads and
    writes P once."""
    n = 5 + 2 * n_landmarks
    nav = np.mean((ms["compass_count"] > 0) | (ms["dvl_count"] > 0))
    flops = (2 * 2 * M + 2) * n * n + nav * (2 * 3 + 2) * n * n
    bytes_ = (1 + nav) * 2 * n * n * itemsize
    return float(flops), float(bytes_)


def floor_steps_per_s(
    n_landmarks: int, itemsize: int, bandwidth: float, flop_rate: float, ms: dict
) -> float:
    """Upper bound on steps/s: the slower of moving P and doing the flops."""
    flops, bytes_ = step_cost(n_landmarks, itemsize, ms)
    return 1.0 / max(flops / flop_rate, bytes_ / bandwidth)


def stack(ms: dict, b: int, steps: int) -> dict:
    """b copies of the first ``steps`` steps of a mission, batch axis first."""
    return {
        k: np.stack([v[:steps] if v.ndim and v.shape[0] == ms["dt"].shape[0] else v] * b)
        for k, v in ms.items()
    }


def time_batched_reference(
    batched_reference: Callable, ms: dict, b: int, steps: int, noise: dict, capacity: int
) -> float:
    """Mission-steps/s of the batch-vectorized numpy float64 reference, with the same state
    size (``capacity`` landmark slots) as the jaxslam run."""
    s = stack(ms, b, steps)
    t0 = time.perf_counter()
    batched_reference(s, noise, capacity)
    return b * steps / (time.perf_counter() - t0)


def run(full: bool, steps: int, repeats: int, batch_steps: int, peers: Peers = NO_PEERS) -> dict:
    """Every measurement of the benchmark (see the module's docstring); sets float64 on."""
    jax.config.update("jax_enable_x64", True)
    sizes = (16, 64, 256) if full else (16, 64)
    batches = (1, 64, 256, 1024) if full else (1, 64)
    bandwidth = copy_bandwidth()
    rates = {jnp.dtype(d).name: matmul_rate(d) for d in (jnp.float32, jnp.float64)}
    results = {
        "machine": machine_name(),
        "steps_per_mission": steps,
        "returns_per_step": M,
        "steps_per_batched_mission": min(batch_steps, steps),
        "copy_bandwidth_GBps": bandwidth / 1e9,
        "matmul_GFLOPs": {k: v / 1e9 for k, v in rates.items()},
        "rows": [],
    }
    for n_lm in sizes:
        ms = bench_mission(n_lm, steps)
        row: dict = {"N": n_lm}
        # numpy peers (float64, one mission)
        noise = {k: np.asarray(v) for k, v in default_params(jnp.float64).noise._asdict().items()}
        if peers.reference is not None:
            t0 = time.perf_counter()
            peers.reference(
                ms["x0"],
                ms["P0"],
                ms["dt"],
                ms["u"],
                ms["compass"],
                ms["compass_count"],
                ms["dvl"],
                ms["dvl_count"],
                ms["z"][..., 0],
                ms["z"][..., 1],
                ms["ids"],
                np.ones((steps, M), bool),
                noise,
            )
            row["numpy_reference_steps_s"] = steps / (time.perf_counter() - t0)
        q = np.concatenate([noise["q_xy"], [noise["q_phi"]], noise["q_v"]]) ** 2
        r = np.array([noise["r_range"], noise["r_bearing"]]) ** 2
        if peers.dense is not None:
            dense_steps = min(steps, 60 if n_lm >= 256 else steps)
            t0 = time.perf_counter()
            peers.dense(
                ms["x0"],
                ms["P0"],
                ms["dt"][:dense_steps],
                ms["u"],
                ms["z"],
                np.ones((steps, M), bool),
                ms["ids"],
                q,
                r,
            )
            row["numpy_dense_textbook_steps_s"] = dense_steps / (time.perf_counter() - t0)
        for dtype in (jnp.float32, jnp.float64):
            tag = jnp.dtype(dtype).name
            # dynamax mixes in float64 constants under x64, so it is timed in float64 only.
            r_nav = np.array([noise["r_heading"], *noise["r_vel"]]) ** 2
            peer = None
            if peers.dynamax is not None and tag == "float64":
                peer = peers.dynamax(ms, n_lm, q, r, r_nav, dtype)
            if peer is not None:
                _, med = timed(peer, max(1, repeats // 2))
                row[f"dynamax_{tag}_steps_s"] = steps / med
            # the peers keep every landmark: so does jaxslam here (the paper's filter)
            params = default_params(dtype)._replace(tentative_window=jnp.asarray(0.0, dtype))
            inputs = to_inputs(ms, dtype)
            b0 = init_belief(ms["x0"], np.sqrt(np.diag(ms["P0"])), n_lm, dtype)
            single = partial(run_filter, params, b0, inputs, association="known")
            first, med = timed(single, repeats)
            row[f"jaxslam_{tag}_steps_s"] = steps / med
            row[f"jaxslam_{tag}_compile_s"] = first - med
            itemsize = jnp.dtype(dtype).itemsize
            row[f"step_flops_{tag}"], row[f"step_bytes_{tag}"] = step_cost(n_lm, itemsize, ms)
            row[f"floor_{tag}_steps_s"] = floor_steps_per_s(
                n_lm, itemsize, bandwidth, rates[tag], ms
            )
            row[f"fraction_of_floor_{tag}"] = (
                row[f"jaxslam_{tag}_steps_s"] / row[f"floor_{tag}_steps_s"]
            )
            nb = min(batch_steps, steps)
            for b in batches[1:]:
                bb = jax.tree.map(lambda a, b=b: jnp.stack([a] * b), b0)
                ib = jax.tree.map(lambda a, b=b, nb=nb: jnp.stack([a[:nb]] * b), inputs)
                for mode in ("vmap", "map"):
                    f = jax.jit(
                        batching.over_missions(
                            partial(run_filter, params, association="known"), mode
                        )
                    )
                    _, med = timed(lambda f=f, bb=bb, ib=ib: f(bb, ib), max(1, repeats // 2))
                    row[f"jaxslam_{tag}_batch{b}_{mode}_mission_steps_s"] = b * nb / med
                if tag == "float64" and peers.batched_reference is not None:
                    row[f"numpy_reference_batch{b}_mission_steps_s"] = time_batched_reference(
                        peers.batched_reference, ms, b, nb, noise, n_lm
                    )
        results["rows"].append(row)
        print(json.dumps(row), flush=True)
    return results


def _ratio(a: float | None, b: float | None, digits: int) -> str:
    return "-" if not a or not b else f"{a / b:.{digits}f}x"


def _rate(v: float | None) -> str:
    return "-" if not v else f"{v:.0f}"


def table(results: dict) -> str:
    """The markdown tables of :func:`run`'s results ("-" where a peer was not run)."""
    lines = [
        f"Machine: {results['machine']}; {results['steps_per_mission']} steps a mission "
        f"({results['steps_per_batched_mission']} in the batched runs), "
        f"M = {results['returns_per_step']}; copy bandwidth "
        f"{results['copy_bandwidth_GBps']:.1f} GB/s; matmul "
        f"{results['matmul_GFLOPs']['float32']:.0f} GFLOP/s f32, "
        f"{results['matmul_GFLOPs']['float64']:.0f} f64.",
        "",
        "One mission (steps/s):",
        "",
        "| N | dense numpy | numpy reference | dynamax f64 | jaxslam f64 | jaxslam f32 | "
        "f64 / dense | f64 / dynamax | f32 floor fraction | compile f64 (s) |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in results["rows"]:
        dyn, dense = r.get("dynamax_float64_steps_s"), r.get("numpy_dense_textbook_steps_s")
        f64 = r["jaxslam_float64_steps_s"]
        lines.append(
            f"| {r['N']} | {_rate(dense)} | {_rate(r.get('numpy_reference_steps_s'))} | "
            f"{_rate(dyn)} | {f64:.0f} | {r['jaxslam_float32_steps_s']:.0f} | "
            f"{_ratio(f64, dense, 0)} | {_ratio(f64, dyn, 1)} | "
            f"{100 * r['fraction_of_floor_float32']:.0f}% | "
            f"{r['jaxslam_float64_compile_s']:.1f} |"
        )
    lines += [
        "",
        "A batch of missions (mission-steps/s):",
        "",
        "| N | batch | numpy reference, vectorized f64 | jaxslam f64 (vmap / map) | "
        "jaxslam f32 (vmap / map) | best f32 / numpy | best f32 floor fraction |",
        "|---|---|---|---|---|---|---|",
    ]
    for r in results["rows"]:
        batches = {
            k.split("batch")[1].split("_")[0]
            for k in r
            if k.startswith("jaxslam_float64_batch") and k.endswith("_vmap_mission_steps_s")
        }
        for b in sorted(batches, key=int):
            ref = r.get(f"numpy_reference_batch{b}_mission_steps_s")
            f64 = [r[f"jaxslam_float64_batch{b}_{m}_mission_steps_s"] for m in ("vmap", "map")]
            f32 = [r[f"jaxslam_float32_batch{b}_{m}_mission_steps_s"] for m in ("vmap", "map")]
            lines.append(
                f"| {r['N']} | {b} | {_rate(ref)} | {f64[0]:.0f} / {f64[1]:.0f} | "
                f"{f32[0]:.0f} / {f32[1]:.0f} | {_ratio(max(f32), ref, 1)} | "
                f"{100 * max(f32) / r['floor_float32_steps_s']:.0f}% |"
            )
    return "\n".join(lines)


def machine_file_name() -> str:
    """This machine's name as a file name part (``bench-<name>.json``)."""
    return "".join(c if c.isalnum() or c in "-_" else "_" for c in platform.node() or "machine")


def main(
    argv=None, peers: Peers = NO_PEERS, out: Path | str = ".", prog: str | None = None
) -> Path:
    """Parse the benchmark's options, run it with ``peers``, write OUT/bench-<machine>.json
    (``out``: the default OUT) and print the tables; returns the file written."""
    ap = Parser(prog=prog, description=__doc__, formatter_class=HelpFormatter)
    ap.add_argument("--full", action="store_true", help="all sizes and batches of the issue")
    ap.add_argument("--steps", type=count(1), default=200, help="steps a mission")
    ap.add_argument("--repeats", type=count(1), default=5, help="timed repeats (median)")
    ap.add_argument(
        "--batch-steps",
        type=count(1),
        default=50,
        help="steps of each mission in the batched runs (the first steps of the same missions)",
    )
    ap.add_argument("--out", default=str(out), help="results folder")
    args = ap.parse_args(argv)
    results = run(args.full, args.steps, args.repeats, args.batch_steps, peers)
    path = Path(args.out) / f"bench-{machine_file_name()}.json"
    write_text_atomic(path, json.dumps(results, indent=2))
    print(table(results))
    print(f"wrote {path}")
    return path
