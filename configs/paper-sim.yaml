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
