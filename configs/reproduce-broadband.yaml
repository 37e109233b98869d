# Broadband soundfield reproduction on the loopback card: a target such as a
# band-limited N-wave (the paper's sonic booms), I = L = 90, one fully coupled
# 30x30 controller, leakage 1e-6, the reference pre-whitened (order 8).
#   bpc-rt target --config configs/reproduce-broadband.yaml --kind n-wave \
#       --duration-ms 100 --band 20 500 --out out/n-wave.wav
#   bpc-rt reproduce --config configs/reproduce-broadband.yaml --target out/n-wave.wav
# Why not the noise-control settings (configs/loopback-broadband.yaml):
# - its two groups have a negative convergence margin at 532-568 Hz (bpc-rt groups
#   check): harmless for a primary whose field the controller also sees, but a
#   target band-limited up to ~560 Hz, whitened, drives that mode;
# - the leak's bias is relative to the reference's power: an N-wave of peak 0.1
#   once a second has an rms of about 0.02 (noise control: 0.3), so leakage 1e-3
#   costs the weak upper band most of its accuracy.
mode: reproduce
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
  kind: noise
  band_hz: [0, 1024]
  level: 0.3
  reference: internal

control:
  paths: from-plant
  path_taps: 90
  filter_taps: 90
  step: 0.1
  leakage: 1.0e-6
  normalized: true
  duration_s: 60
  off_s: 5
  fade_s: 0.5
  measure_s: 10

reproduce:
  prewhiten_order: 8
  prewhiten_floor_db: -40
