# A lab's identification at 48 kHz on the loopback card: 30 mics x 30 sources,
# paths of I = 1024 taps (21 ms: the card's block latency, the converters and the
# acoustic delay), plant responses of 1024 taps, 10 s of white noise on all
# sources at once in 2 repetitions (`bpc-rt identify --config configs/loopback-48k.yaml`,
# the figure of tools/bench_identify.py's 48 kHz scenario).
fs: 48000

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
  ir_fft_size: 16384
  ir_taps: 1024

audio:
  backend: loopback
  block: 256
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
  kind: noise
  band_hz: [0, 8000]
  level: 0.3
  reference: internal

control:
  paths: from-plant
  path_taps: 1024
  filter_taps: 256
  step: 0.1
  leakage: 0.001
  normalized: true
  duration_s: 60
  off_s: 5
  fade_s: 0.5
  measure_s: 10

identify:
  excitation: noise
  duration_s: 10
  repetitions: 2
  out: out/paths-48k.npz
