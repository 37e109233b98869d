# The device backend on a real audio server with no sound card: JACK's dummy
# driver, 34 inputs / 31 outputs at 2048 Hz, and bpc-rt jack-plant playing
# this config's simulated plant between the controller's PortAudio ports.
#   jackd -n bpc -d dummy -r 2048 -p 32 -C 34 -P 31 &
#   JACK_DEFAULT_SERVER=bpc bpc-rt jack-plant --server bpc \
#       --config configs/jack-loopback.yaml &
#   JACK_DEFAULT_SERVER=bpc bpc-rt identify --config configs/jack-loopback.yaml
#   JACK_DEFAULT_SERVER=bpc bpc-rt control --config configs/jack-loopback.yaml
# (identification writes out/jack-paths.npz, which control.paths names: on a device
# the paths are measured through the stream, never taken from the plant)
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
  backend: device
  host_api: JACK
  device: system          # PortAudio's device for the server's own ports
  channels_in: 34
  channels_out: 31
  latency: low
  block: 32
  # standard layout: in 1 = reference, 2-31 = error mics, 32-33 = interior;
  # out 1-30 = sources, 31 = primary
  inputs: {reference: 1, error_mics: "2-31", interior_mics: "32-33"}
  outputs: {sources: "1-30", primary: 31}

# the plant that bpc-rt jack-plant plays, and the from-plant model: through
# PortAudio and JACK (blocksize 32) the loop takes 2 blocks (measured)
loopback:
  latency_blocks: 2      # the card's block latency
  converter_delay: 16    # samples, the converters' own delay in every path
  snr_db: 40

signal:
  kind: tone
  frequency_hz: 300
  level: 0.5
  reference: internal

control:
  paths: out/jack-paths.npz
  path_taps: 200
  filter_taps: 10
  step: 0.03
  leakage: 0.001
  normalized: true
  duration_s: 30
  off_s: 2
  fade_s: 0.5
  measure_s: 4

identify:
  out: out/jack-paths.npz   # what control.paths reads
