# A close camera (256 mm); every other value drawn from core.sim.trial_scenarios.TrialRanges
# (the draw of dev-stream seed 500). Error sources at their defaults.
camera:
  width: 1280
  height: 960
  focal_px: 1773.019
  baseline_mm: 61.513
  distance_mm: 256.0
  tilt_deg: 32.109
needle:
  radius_mm: 13.588
  wire_diameter_mm: 0.917
  specularity: 0.969
wound:
  length_mm: 65.487
  width_mm: 8.524
  height_mm: 11.636
  sutures: 4
lighting:
  intensity: 0.86
noise:
  sensor_sigma: 3.332
seed: 1798508282
