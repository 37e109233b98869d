# The paper's experiment on a real 32-channel card, as a lab service.
# Copy to /etc/bpc-rt/lab.yaml, fill in the device, check the channel maps
# against your wiring, then: identify once (mode: identify), control for ever.
# Check it with:  bpc-rt config validate /etc/bpc-rt/lab.yaml

# What `bpc-rt run` (the service's ExecStart) does. Switch the lab from
# identification to control by editing this one line and restarting:
#   mode: identify   measure the 900 secondary paths into control.paths, then exit
#   mode: control    load them and control until the service is stopped
mode: identify

# The control rate, Hz: the controller's own (the paper ran at 2048 Hz). The card
# streams at audio.fs, an integer multiple R of it: every input is decimated and
# every output interpolated between them (docs/multirate.md). Here R = 16: the
# card's JACK period of 256 frames is a control block of 16, and the control band
# may reach 0.4 fs = 1200 Hz. A 44.1 kHz card: audio.fs 44100, fs 2756.25 (R = 16).
fs: 3000

geometry:
  sphere_radius: 0.30        # m, radius of the error-microphone sphere
  n_mics: 30                 # error microphones (and as many secondary sources)
  mic_layout: paper          # the paper's 30 mics on 8 rings
  source_radius: 0.85        # m: the loudspeakers on a sphere of 1.70 m diameter
  primary: {distance: 4.0, azimuth_deg: 0.0, elevation_deg: 0.0}   # the noise source
  interior_mics:             # measurement mics inside the sphere (not used for control)
    - {name: centre, radius_fraction: 0.0}
    - {name: mid-radius, radius_fraction: 0.5, azimuth_deg: 90.0}
  groups:                    # the paper's two block-diagonal sub-controllers
    - {mics: "1-16", sources: "1-16"}
    - {mics: "17-30", sources: "17-30"}

audio:
  backend: device            # a real card through PortAudio (ALSA or JACK)
  device: "FILL IN"          # a substring of the card's name: see `bpc-rt devices`
  host_api: JACK             # or ALSA; null: any host API that has the device
  fs: 48000                  # the card's rate, Hz (the JACK server's -r)
  block: 256                 # frames per callback at the card's rate (a multiple of R)
  latency: low               # PortAudio latency: low, high, or seconds
  channels_in: 32            # channels opened on the card
  channels_out: 32
  # Channel numbers count from 1, as printed on the card.
  # The reference is bpc-rt's own command signal (signal.reference: internal),
  # so no input is spent on it; 30 error mics and 2 interior mics fill 32 inputs.
  inputs:
    error_mics: "1-30"       # error mic m on input m (m in the geometry's order)
    interior_mics: "31-32"   # centre, mid-radius
  outputs:
    sources: "1-30"          # loudspeaker j on output j, next to error mic j
    primary: 31              # the primary (noise) source's amplifier

signal:                      # what bpc-rt plays on the primary source
  kind: tone                 # tone, noise (band_hz) or wav
  frequency_hz: 300
  level: 0.5                 # peak of the command, full scale 1.0
  reference: internal        # the FXLMS reference is the command itself

identify:
  excitation: noise          # white noise on all 30 sources at once, least squares
  level: 0.1                 # rms of each source's excitation: start low
  duration_s: 30
  repetitions: 2
  silence_s: 2
  out: /var/lib/bpc-rt/paths.npz   # where identification writes the paths

control:
  paths: /var/lib/bpc-rt/paths.npz # the identified paths (the same file as identify.out)
  path_taps: 300             # I: taps of each secondary-path model (100 ms at 3 kHz)
  filter_taps: 16            # L: taps of each control filter
  step: 0.03                 # normalised step (live: SIGHUP)
  leakage: 0.001             # leakage beta' (live: SIGHUP)
  normalized: true
  duration_s: 0              # 0: run until the service is stopped
  off_s: 2                   # control-off measurement at start, s
  fade_s: 0.5                # fade-in of the control outputs, s
  measure_s: 4               # control-on measurement window of the report, s
  output_limit: 1.0          # limiter: largest output sample (live: SIGHUP)
  divergence_db: 20          # trip when the mics get this much louder (live: SIGHUP)

service:
  state_dir: /var/lib/bpc-rt # checkpoints, status.json, report.json (StateDirectory=)
  checkpoint_s: 60           # a checkpoint of the weights every minute, and at exit
  keep_checkpoints: 3
  warm_start: true           # after a restart, start from the newest matching checkpoint
  status_s: 1.0              # status.json rewritten every second (bpc-rt status)
