# Defaults of the burned-skin generator (synthetic/skin_config.py). `asap generate skin
# --config FILE` reads a file like this one; any key may be left out, unknown keys are errors.
# Lengths in metres, angles in degrees (*_deg), ranges are [low, high] drawn per frame or sequence.

sheet:
  size: [0.14, 0.1]               # (tuple[float, float]) x by y (m)
  thickness: 0.002                # (float) skin thickness; also the flex's radius x 2
  mesh_spacing: 0.009             # (float) grid step of the triangulation (m)
  density: 1100.0                 # (float) kg/m^3 (soft tissue)
  young: 30000.0                  # (float) Pa; a soft silicone skin pad
  poisson: 0.3                    # (float)
  damping: 0.002                  # (float) elastic damping (s)
  friction: 0.8                   # (float) skin on the wet bed
  contact_timeconst: 0.01         # (float) solref of flex-bed contacts (s)
  joint_timeconst: 0.008          # (float) solref of burn-skin and grasp joints (s)
  timestep: 0.006                 # (float) physics step (s); sequences only (1.5x real time here)
  texture_size: 512               # (int) the sheet's texture, pixels per side

burns:
  count: 3                        # (int)
  radius: [0.009, 0.015]          # (tuple[float, float]) mean outline radius (m) before elongation
  corners: 16                     # (int) outline polygon corners (= boundary joints)
  margin: 0.008                   # (float) from the sheet's edge and between burns (m)
  rim_width: [0.0015, 0.004]      # (tuple[float, float]) inflamed rim outside the outline (m)

bed:
  size: [0.2, 0.15]               # (tuple[float, float]) tissue bed under the sheet, x by y (m)

tools:
  p_grasper: 0.7                  # (float) single frames: the grasper is in view
  p_blade: 0.5                    # (float) single frames: the blade is in view
  p_lifted: 0.5                   # (float) single frames: the grasper lifts the skin
  lift_height: [0.004, 0.025]     # (tuple[float, float]) lifted fold's apex above the bed (m)
  lift_width: [0.008, 0.02]       # (tuple[float, float]) fold's Gaussian sigma (m)
  p_removed: 0.15                 # (float) single frames: a burn has been cut away
  shaft_elevation_deg: [40.0, 70.0] # (tuple[float, float])

blood:
  max_smears: 6                   # (int) blood smears on the skin
  p_pool: 0.4                     # (float) a wound bed (removed burn) holds pooled blood

camera:
  fovy_deg: 42.0                  # (float) RealSense D435 colour stream, vertical
  distance: [0.18, 0.3]           # (tuple[float, float]) camera height above the bed (m)
  tilt_deg: [0.0, 25.0]           # (tuple[float, float]) optical axis from vertical
  yaw_deg: [-8.0, 8.0]            # (tuple[float, float]) image rotation jitter
  target_jitter: 0.01             # (float) look-at point offset from board centre (m)

lights:
  headlight: [0.25, 0.45]         # (tuple[float, float])
  diffuse: [0.35, 0.75]           # (tuple[float, float])
  height: [0.4, 0.9]              # (tuple[float, float])
  spread: 0.35                    # (float) horizontal offset range of lights (m)

sensor:
  baseline: 0.05                  # (float) stereo baseline (m)
  focal_px: 385.0                 # (float) depth imager focal length at 640 px width
  subpixel: 0.08                  # (float) disparity noise (px, 1 sigma)
  quantization: 0.001             # (float) output step (m)
  min_range: 0.11                 # (float)
  max_range: 3.0                  # (float)
  edge_threshold: 0.004           # (float) depth jump that marks an edge (m)
  edge_dropout: 0.6               # (float) probability an edge pixel is lost
  random_dropout: 0.002           # (float)
  glint_threshold: 235            # (int) RGB value above which the IR saturates
  liquid_dropout: 0.12            # (float) extra loss over liquid at turbulence 1
  stereo_shadow: true             # (bool) the occlusion band left of near objects

render:
  shadows: false                  # (bool) +25 ms/frame at 640x480 on llvmpipe
  shadow_size: 1024               # (int)
  msaa_samples: 0                 # (int)
  rgb_noise: 2.0                  # (float) sensor noise, 1 sigma in 8-bit units

dataset:
  split_ratios: [0.8, 0.1, 0.1]   # (tuple[float, float, float]) train, val, test
  min_visible_pixels: 25          # (int) smaller instances are not annotated
  sequence_fps: 15.0              # (float)
