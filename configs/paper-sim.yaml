# The paper's simulation set-up (Epain & Friot, section 3.1):
# 30 error mics on a sphere of radius 0.30 m, along 8 rings; 30 secondary
# sources at their homothetic images on a sphere of radius 0.60 m; one primary
# source 4 m away in the horizontal plane of the centre; free-field point
# monopoles, G = exp(-jkr)/r; about 160 observation points inside the sphere.
fs: 2048

geometry:
  sphere_radius: 0.30
  n_mics: 30
  mic_layout: paper
  source_radius: 0.60
  primary:
    distance: 4.0
    azimuth_deg: 0.0
    elevation_deg: 0.0
  observation_points: 160
  interior_mics:
    - {name: centre, radius_fraction: 0.0}
    - {name: mid-radius, radius_fraction: 0.5, azimuth_deg: 90.0}
  # the paper's experiment: two 16x16 sub-controllers (block-diagonal)
  groups:
    - {mics: "1-16", sources: "1-16"}
    - {mics: "17-30", sources: "17-30"}

acoustics:
  speed_of_sound: 340.0
  ir_fft_size: 8192
  ir_taps: 256

simulate:
  freq:
    fmin: 20
    fmax: 1000
    fstep: 1
    beta: 0.9
  # the time-domain studies (section 3.3) on the loopback card, one 30x30
  # controller as in the paper; fs stays 2048 Hz (the paper ran 8192 Hz: there
  # L = 10 taps span a quarter of a 200 Hz period and the tones below ~250 Hz
  # need far longer to converge, see docs/reproduction.md)
  time:
    fmin: 200
    fmax: 1000
    fstep: 10
    tone_groups: full
    noise_groups: full
    converge_samples: 32768
    measure_samples: 1000
    noise_band_hz: [0, 900]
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

control:
  paths: from-plant
  path_taps: 200
  filter_taps: 10
  step: 0.06
  leakage: 0.0001
  normalized: true
