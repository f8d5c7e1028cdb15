# Defaults of the synthetic peg-transfer generator (synthetic/config.py). `asap generate peg
# --config FILE` reads a file like this one; any key may be left out, unknown keys are errors.
# Lengths in metres, angles in degrees (*_deg), ranges are [low, high] drawn per frame.

board:
  size: [0.3, 0.2]                  # (tuple[float, float]) board top, x by y (m)
  thickness: 0.012                  # (float)
  wall_height: 0.016                # (float) tray rim that holds the blood
  pole_radius: 0.0025               # (float)
  pole_height: 0.035                # (float)
  group_offset_x: 0.075             # (float) centre of each 6-pole group from board centre
  pole_spacing: 0.034               # (float) between neighbouring poles of a group
  peg_height: 0.012                 # (float)
  peg_outer_radius: 0.011           # (float) circumradius of the peg's outer polygon
  peg_inner_radius: 0.005           # (float) circumradius of the hole (pole goes through)
  n_pegs: 6                         # (int)
  p_hexagonal: 0.5                  # (float) else triangular
  p_peg_on_board: 0.1               # (float) peg lying on the board off any pole

camera:
  fovy_deg: 42.0                    # (float) RealSense D435 colour stream, vertical
  distance: [0.3, 0.5]              # (tuple[float, float]) camera height above the board (m)
  tilt_deg: [0.0, 25.0]             # (tuple[float, float]) optical axis from vertical
  yaw_deg: [-8.0, 8.0]              # (tuple[float, float]) image rotation jitter
  target_jitter: 0.015              # (float) look-at point offset from board centre (m)

lights:
  headlight: [0.25, 0.45]           # (tuple[float, float])
  diffuse: [0.35, 0.75]             # (tuple[float, float])
  height: [0.4, 0.9]                # (tuple[float, float])
  spread: 0.35                      # (float) horizontal offset range of lights (m)

tools:
  p_second_tool: 0.4                # (float)
  p_holds_peg: 0.3                  # (float) single frames: tool 1 holds a lifted peg
  p_at_peg: 0.0                     # (float) single frames: else tool 1's jaws at a seated peg's wall, a grasp (0: off)
  at_peg_height: [0.0, 0.02]        # (tuple[float, float]) there: the jaw pivot over the grasp's height (m)
  p_insulated_shaft: 0.9            # (float) a dark insulated shaft, metal wrist and jaws (else all metal; 0: off)
  shaft_value: [0.03, 0.22]         # (tuple[float, float]) the insulated shaft's grey level
  tip_height: [0.01, 0.08]          # (tuple[float, float]) above the board (m)
  shaft_elevation_deg: [35.0, 70.0] # (tuple[float, float])
  jaw_open_deg: [0.0, 35.0]         # (tuple[float, float])

blood:
  level: [0.25, 0.75]               # (tuple[float, float]) surface height as a fraction of peg height
  opacity: [0.72, 0.92]             # (tuple[float, float]) material alpha of the liquid
  hfield_resolution: 84             # (int) liquid surface grid samples per side (a mesh; the name is historical)
  max_wave_amplitude: 0.003         # (float) crest height at turbulence 1 (m)
  wavelength: [0.015, 0.06]         # (tuple[float, float])
  wave_speed: [0.02, 0.08]          # (tuple[float, float]) phase speed at turbulence 1 (m/s)
  max_clots: 14                     # (int) floating clots at turbulence 1
  clot_radius: [0.002, 0.007]       # (tuple[float, float])
  texture_size: 128                 # (int)
  drift_speed: 0.03                 # (float) texture drift at turbulence 1 (m/s)
  specular: [0.5, 1.0]              # (tuple[float, float])

sensor:
  baseline: 0.05                    # (float) stereo baseline (m)
  focal_px: 385.0                   # (float) depth imager focal length at 640 px width
  subpixel: 0.08                    # (float) disparity noise (px, 1 sigma)
  quantization: 0.001               # (float) output step (m)
  min_range: 0.11                   # (float)
  max_range: 3.0                    # (float)
  edge_threshold: 0.004             # (float) depth jump that marks an edge (m)
  edge_dropout: 0.6                 # (float) probability an edge pixel is lost
  random_dropout: 0.002             # (float)
  glint_threshold: 235              # (int) RGB value above which the IR saturates
  liquid_dropout: 0.12              # (float) extra loss over liquid at turbulence 1
  stereo_shadow: true               # (bool) the occlusion band left of near objects

render:
  shadows: false                    # (bool) +25 ms/frame at 640x480 on llvmpipe
  shadow_size: 1024                 # (int)
  msaa_samples: 0                   # (int)
  rgb_noise: 2.0                    # (float) sensor noise, 1 sigma in 8-bit units

dataset:
  split_ratios: [0.8, 0.1, 0.1]     # (tuple[float, float, float]) train, val, test
  min_visible_pixels: 25            # (int) smaller instances are not annotated
  sequence_fps: 15.0                # (float)
