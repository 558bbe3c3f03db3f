"""Test-wide JAX settings: float64 and strict rank promotion (the library never sets them), and
one persistent compilation cache for the whole run, and the array shapes of the typed modules
checked at every call (:data:`TYPECHECKED`).

The cache: every pytest process of ``make test`` and every ``jaxslam`` subprocess the tests
start (they inherit the environment set here) store the programs they compile in one folder,
``.pytest_cache/jax-compilation-cache`` unless ``JAX_COMPILATION_CACHE_DIR`` names another, and
load them instead of compiling again: the suite compiles the same filter, simulator and
detector programs in many tests and processes. A cached program is the compiled program
itself (the key covers the computation, its shapes, the compiler options and the JAX and XLA
versions), so results are the same with or without it. ``make clean`` removes it.
"""

import os
from pathlib import Path

# Under pytest-xdist (`make test` runs two workers, one a core) each worker, and every jaxslam
# process it starts, keeps XLA to one compute thread: two processes of two threads each on a
# two-core machine thrash (measured several times slower). Read by XLA when its CPU backend
# starts, so it must be set before the first computation.
if os.environ.get("PYTEST_XDIST_WORKER") and "xla_cpu_multi_thread_eigen" not in os.environ.get(
    "XLA_FLAGS", ""
):
    # (one flag: the often-quoted "intra_op_parallelism_threads=1" after it is not an XLA flag,
    # and XLA reads no flag after such a word)
    os.environ["XLA_FLAGS"] = (
        os.environ.get("XLA_FLAGS", "") + " --xla_cpu_multi_thread_eigen=false"
    ).strip()

# The compiler settings of the jaxslam command and the experiments (jaxslam.xla_setup: XLA's
# elemental emitters, about half the compile time of a filter program), for this process and
# the jaxslam processes the tests start.
from jaxslam import xla_setup  # noqa: E402  (imports neither JAX nor the typed modules)

xla_setup.configure()

import jax  # noqa: E402  (after XLA_FLAGS)
import pytest  # noqa: E402
from jaxtyping import install_import_hook  # noqa: E402

# Shapes checked at runtime: every annotated function of these modules (``Float[Array, "n n"]``
# and kin) is wrapped by jaxtyping + beartype when the tests import it, so a call with an
# array of the wrong shape, dtype kind or rank fails in the tests (at trace time under jit).
# The hook must be installed before anything imports the package.
TYPECHECKED = (
    "jaxslam.association",
    "jaxslam.grid",
    "jaxslam.loop_closure",
    "jaxslam.metrics",
    "jaxslam.models",
    "jaxslam.sim",
)
install_import_hook(list(TYPECHECKED), "beartype.beartype")

_CACHE = {
    "JAX_COMPILATION_CACHE_DIR": str(
        Path(__file__).resolve().parents[1] / ".pytest_cache" / "jax-compilation-cache"
    ),
    "JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS": "0",
    "JAX_PERSISTENT_CACHE_MIN_ENTRY_SIZE_BYTES": "0",
}
for _name, _value in _CACHE.items():
    os.environ.setdefault(_name, _value)  # for the subprocesses; this one is set below

jax.config.update("jax_enable_x64", True)
jax.config.update("jax_numpy_rank_promotion", "raise")
jax.config.update("jax_compilation_cache_dir", os.environ["JAX_COMPILATION_CACHE_DIR"])
jax.config.update(
    "jax_persistent_cache_min_compile_time_secs",
    float(os.environ["JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS"]),
)
jax.config.update(
    "jax_persistent_cache_min_entry_size_bytes",
    int(os.environ["JAX_PERSISTENT_CACHE_MIN_ENTRY_SIZE_BYTES"]),
)


@pytest.fixture(autouse=True, scope="module")
def _release_compiled_programs():
    """Drop JAX's compiled programs after each test module: the suite compiles hundreds of
    them, and holding all in one process has aborted XLA's compiler on a small machine."""
    yield
    jax.clear_caches()


# `make test-fast` runs the tests not marked slow (`pytest -m "not slow"`). Slow: whole modules
# whose tests run missions end to end, start processes, or compile many filters against the
# reference (test_ekf.py: over 5 min of CPU; the others judged from what they run, not yet
# measured test by test on an idle machine); single tests measured above a few
# seconds (`pytest --durations`: about 3 s of CPU and more); and the tests that use the
# module-scoped fixtures measured slow (whichever test comes first pays for them).
SLOW_MODULES = frozenset(
    {
        "test_checkpoint.py",
        "test_ekf.py",
        "test_hostile.py",
        "test_issue18_cli.py",
        "test_issue18_defaults.py",
        "test_issue18_input.py",
        "test_issue18_library.py",
        "test_issue18_options.py",
        "test_issue18_outputs.py",
        "test_joint_tuning.py",
        "test_montecarlo.py",
        "test_montecarlo_modes.py",
        "test_nav_gate_default.py",
        "test_odometry_bias.py",
        "test_reliability.py",
        "test_tuning_cli.py",
        "test_fit_noise_search.py",
    }
)
SLOW_TESTS = frozenset(
    {
        "test_association.py::test_candidate_limit_is_reported",
        "test_robust.py::test_a_student_t_run_keeps_p_positive_definite_over_a_million_steps",
        "test_smoother.py::test_run_smooth_writes_a_smoothed_track_more_accurate_than_the_causal_one",
        "test_capacity.py::test_growing_run_equals_the_full_capacity_run",
        "test_capacity.py::test_growing_run_under_grad",
        "test_association.py::test_gate_icnn_and_jcbb_match_brute_force",
        "test_association.py::test_icnn_and_nn_exclusion",
        "test_association.py::test_jcbb_gate_sweep_compiles_once",
        "test_association.py::test_jcbb_work_bound_returns_best_so_far_and_reports_it",
        "test_cli.py::test_batched_run_of_two_logs_equals_separate_runs",
        "test_cli.py::test_bench_subcommand_forwards_to_the_experiment_script",
        "test_cli.py::test_console_script_help_lists_defaults",
        "test_cli.py::test_outputs_never_overwrite_foreign_folders",
        "test_cli.py::test_readme_example_runs",
        "test_cli.py::test_run_detects_the_loop_of_a_one_loop_log_in_the_logs_own_time",
        "test_cli.py::test_unsafe_mission_names_stay_inside_out",
        "test_docs.py::test_simulate_and_run_as_shown_write_their_outputs",
        "test_grid.py::test_simulated_log_round_trip_grids_back_to_the_simulator_inputs",
        "test_logs.py::test_read_large_file_bit_exact",
        "test_loop_closure.py::test_detector_matches_reference_on_random_timelines",
        "test_loop_closure.py::test_event_scoring_matches_reference",
        "test_loop_closure.py::test_settings_sweep_compiles_once_and_equals_separate_runs",
        "test_loop_closure.py::test_smooth_f1_gradient_is_finite_and_matches_finite_differences",
        "test_loop_closure.py::test_smooth_f1_of_hard_detections_is_f1_when_windows_do_not_overlap",
        "test_loop_closure.py::test_table_detector_equals_scan_detector_and_reference",
        "test_loop_closure.py::test_table_overflow_is_flagged_and_keeps_the_first_steps",
        "test_paper.py::test_monte_carlo_chunked_and_resumed_equal_one_batch_and_single_runs",
        "test_sim.py::test_batch_equals_single_runs",
        "test_sim.py::test_mission_loop_truth_one_loop",
        "test_sim.py::test_sonar_overflow_dense_field",
        "test_tuning.py::test_interrupted_search_resumes_to_the_same_result",
        "test_tuning.py::test_search_best_is_argmax_of_scored_and_beats_default",
    }
)
SLOW_FIXTURES = frozenset(
    {
        "test_cli.py::run_dir",
        "test_sim.py::batch",
        "test_sim.py::realistic",
        "test_tuning.py::synthetic",
    }
)


def pytest_collection_modifyitems(items):
    for item in items:
        module = item.path.name
        if (
            module in SLOW_MODULES
            or f"{module}::{item.originalname}" in SLOW_TESTS
            or any(f"{module}::{name}" in SLOW_FIXTURES for name in item.fixturenames)
        ):
            item.add_marker(pytest.mark.slow)
