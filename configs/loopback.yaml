# The embedded default: `bpc-rt control` with no --config, and `make run`.
# The paper's set-up on the loopback card (a simulated sound card playing the
# free-field plant): 30 mics x 30 sources as two block-diagonal groups,
# a 300 Hz tone, I = 200, L = 10, fs = 2048 Hz, blocks of 32.
fs: 2048

geometry:
  sphere_radius: 0.30
  n_mics: 30
  mic_layout: paper
  source_radius: 0.60
  primary: {distance: 4.0, azimuth_deg: 0.0, elevation_deg: 0.0}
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

audio:
  backend: loopback
  block: 32
  # standard layout: in 1 = reference, 2-31 = error mics, 32-33 = interior;
  # out 1-30 = sources, 31 = primary
  inputs: {reference: 1, error_mics: "2-31", interior_mics: "32-33"}
  outputs: {sources: "1-30", primary: 31}

loopback:
  latency_blocks: 1      # the card's block latency
  converter_delay: 16    # samples, the converters' own delay in every path
  snr_db: 40
  paced: false

signal:
  kind: tone
  frequency_hz: 300
  level: 0.5
  reference: internal

control:
  paths: from-plant
  path_taps: 200
  filter_taps: 10
  step: 0.03
  leakage: 0.001
  normalized: true
  duration_s: 20
  off_s: 2
  fade_s: 0.5
  measure_s: 4
