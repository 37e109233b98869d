# The paper's set-up on a loopback card that streams at 48 kHz, controlled at
# 3 kHz (R = 16; docs/multirate.md): 30 mics x 30 sources as two block-diagonal
# groups, a 300 Hz tone. The card's blocks of 256 frames are control blocks of
# 16; every input is decimated and every output interpolated by a minimum-phase
# low-pass flat to 1200 Hz and 60 dB down from 1800 Hz. The simulated plant runs
# at 48 kHz (4096-tap responses) with white sensor noise over the card's band.
fs: 3000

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
  ir_fft_size: 8192      # at the control rate; the plant uses 16 times as many at 48 kHz
  ir_taps: 256

audio:
  backend: loopback
  fs: 48000              # the card's rate
  block: 256             # the card's frames per callback (a multiple of R)
  inputs: {reference: 1, error_mics: "2-31", interior_mics: "32-33"}
  outputs: {sources: "1-30", primary: 31}

loopback:
  latency_blocks: 1
  converter_delay: 48    # the card's samples (1 ms)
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
