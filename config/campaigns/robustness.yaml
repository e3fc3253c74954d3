# The robustness scenarios of docs/robustness.md as a Monte Carlo campaign: every plant,
# disturbance and sensor difference there, each drawn over a range wider than its single point,
# all together in every run, on the demo's full mission (both experiments). Fly it with
#   halo_campaign config/campaigns/robustness.yaml --out campaign_robustness
# (about 14 s of CPU per run on the 2-core development machine, more under load: 23 min for the
# 200 runs on two free cores; --workers N spreads them, --runs N flies the first N only, the
# same N runs of the 200). docs/campaigns.md has the format.
runs: 200
seed: 1
sample:
  # mass +15 % / -10 %
  simulator.plant_mass_scale: {uniform: [0.85, 1.2]}
  simulator.plant_inertia_scale: {uniform: [0.9, 1.15]}
  # 0.3 kg at link 3 (0.45 m along it): up to 0.45 kg anywhere along link 3
  simulator.plant_extra_masses: {uniform: [[3.0, 0.0, 0.0], [3.0, 0.6, 0.45]]}
  # wind 3 N + 1 N gust at 1 Hz: up to 4 N each way, gusts to 1.5 N at 0.2-2 Hz
  simulator.wind_force: {uniform: [[-4.0, -4.0, 0.0], [4.0, 4.0, 0.0]]}
  simulator.wind_gust_amplitude: {uniform: [0.0, 1.5]}
  simulator.wind_gust_frequency: {log_uniform: [0.2, 2.0]}
  # downwash 5 %
  simulator.object_downwash: {uniform: [0.0, 0.08]}
  # rotors +-10 %, lag 0.08 s
  simulator.plant_rotor_gains: {uniform: [0.88, 1.12], size: 8}
  simulator.plant_rotor_time_constant: {uniform: [0.02, 0.1], size: 1}
  # mocap 30 ms late, 3x noise
  simulator.mocap_latency: {uniform: [0.005, 0.04]}
  simulator.mocap_position_noise: {log_uniform: [0.0005, 0.002]}
  simulator.mocap_attitude_noise: {log_uniform: [0.002, 0.008]}
  # the object (the mission and the simulator both know its mass)
  grasp_object.mass: {uniform: [1.0, 1.6]}
