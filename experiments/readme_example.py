"""The README's ten-line example (kept runnable; tests/test_cli.py runs it)."""

import jax

import jaxslam
from jaxslam import metrics, sim

jax.config.update("jax_enable_x64", True)  # optional: float64 (the library never sets it)
mission = sim.simulate_jit(jax.random.key(0), "one_loop")  # a simulated mission with truth
params = jaxslam.default_params()  # noise sigmas and gate probabilities, all traced arrays
belief0 = jaxslam.init_belief(mission.initial_pose, [0.1, 0.1, 0.02, 0.05, 0.05], n_max=128)
final, out = jaxslam.run_filter(params, belief0, mission.inputs, association="known")
print("ATE [m]:", metrics.ate(out.pose[:, :2], mission.true_pose[:, :2]))
