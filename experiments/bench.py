"""Speed of jaxslam against its peers, all on the same missions in one run.

    python experiments/bench.py            # quick: N in {16, 64}, batch in {1, 64}
    python experiments/bench.py --full     # N in {16, 64, 256}, batch in {1, 64, 256, 1024}

jaxslam.benchmark (``jaxslam bench``) with the peers of a source checkout: the tests'
independent numpy float64 reference (tests/reference_ekf.py), the same model vectorized over
the batch in numpy and a dense textbook numpy EKF-SLAM (experiments/peers.py), and dynamax's
extended_kalman_filter when dynamax is installed (``pip install -e '.[bench]'``). Writes
experiments/results/bench-<machine>.json and prints a markdown table.
"""

from __future__ import annotations

import common

from experiments.peers import batched_reference, dense_ekf_slam, dynamax_ekf
from jaxslam import benchmark
from tests.reference_ekf import run_reference

PEERS = benchmark.Peers(
    reference=run_reference,
    dense=dense_ekf_slam,
    dynamax=dynamax_ekf,
    batched_reference=batched_reference,
)


def main(argv=None) -> None:
    benchmark.main(argv, PEERS, out=common.RESULTS, prog="bench.py")


if __name__ == "__main__":
    main()
