# The paper's experiment (Epain & Friot, section 4) on the loopback card:
# 30 mics on a sphere of radius 0.29 m (the radius the paper fits to the measured
# first eigenfrequency, about 585 Hz), 30 sources on a sphere of 1.70 m diameter,
# the primary a few metres away, fs 2048 Hz, two interior mics (centre, mid-radius).
# Broadband: two 16x16 / 14x14 sub-controllers (mics and sources 1-16 and 17-30,
# which the paper layout's order puts in two spatial blocks, top and bottom),
# white noise 0-1024 Hz, L = I = 90. Tones: 100-700 Hz in 5 Hz steps, I = 200,
# L = 10, on one 30x30 controller as in the paper (its tonal controller was 32x32).
#   bpc-rt simulate time --config configs/paper-experiment.yaml --signal tone --out out/exp-tone
#   bpc-rt simulate time --config configs/paper-experiment.yaml --signal noise --out out/exp-noise
fs: 2048

geometry:
  sphere_radius: 0.29
  n_mics: 30
  mic_layout: paper
  source_radius: 0.85
  primary: {distance: 4.0, azimuth_deg: 0.0, elevation_deg: 0.0}
  observation_points: 160
  interior_mics:
    - {name: centre, radius_fraction: 0.0}
    - {name: mid-radius, radius_fraction: 0.5, azimuth_deg: 90.0}
  groups:
    - {mics: "1-16", sources: "1-16"}
    - {mics: "17-30", sources: "17-30"}

acoustics:
  speed_of_sound: 340.0
  ir_fft_size: 8192
  ir_taps: 256

simulate:
  freq: {fmin: 100, fmax: 700, fstep: 5, beta: 0.9}
  time:
    fmin: 100
    fmax: 700
    fstep: 5
    tone_groups: full
    converge_samples: 32768      # 16 s from zero weights at each frequency (the experiment:
                                 # 16 s a frequency, a continuous sweep that starts warm)
    measure_samples: 1000
    noise_band_hz: [0, 1024]
    noise_filter_taps: 90
    noise_path_taps: 90
    noise_step: 0.1
    noise_converge_samples: 61440
    noise_measure_samples: 16384

audio:
  backend: loopback
  block: 32

loopback:
  latency_blocks: 1
  converter_delay: 16
  snr_db: null
  paced: false

signal:
  kind: tone
  frequency_hz: 300
  level: 0.5
  band_hz: [0, 1024]
  reference: internal

control:
  paths: from-plant
  path_taps: 200
  filter_taps: 10
  step: 0.06
  leakage: 0.0001
  normalized: true
