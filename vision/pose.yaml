# Pose estimation from an object mask + depth + camera (vision.pose.PoseEstimator).
# Loaded into vision.pose.PoseConfig; unknown keys are rejected (naming the nearest valid one).
# Units: metres, radians, pixels. Object frames: pegs/poles at their geometric centre, z along
# the axis; tools at the jaw pivot with z up the shaft (as the ground truth of the dataset).
board_z: 0.0               # (float) world height of the board top (m); pegs and poles stand on it
snap_to_board: 0.003       # (float) a top surface within this of its seated height snaps to it (m); 0 = never
axis: world_z              # (str) object axis: "world_z" (pegs stand upright, on the board or in the jaws) or "fit" (RANSAC plane normal of the top)
min_mask_pixels: 12        # (int) smaller masks give an invalid pose
min_depth_points: 6        # (int) fewer valid depth readings in the mask: the height comes from the board prior
use_board_prior: true      # (bool) allow the seated-height prior when depth is missing (else the pose is invalid)
top_band: 0.0025           # (float) depth points within this below the top height count as top surface (m)
shape: auto                # (str) peg shape when the caller does not give one: "auto" (fit both), "hex" or "tri"
fill:
  enabled: true            # (bool) dilate the mask and fill depth holes inside it before estimating
  kernel: 7                # (int) dilation kernel size (pixels); 0 = fill inside the mask only
  kernel_shape: ellipse    # (str) structuring element: ellipse, rect or cross
  method: nearest          # (str) nearest, inpaint (cv2 Telea) or normalized (normalised convolution)
  max_distance_px: 0.0     # (float) leave holes farther than this from a valid pixel unfilled; 0 = no limit
fit:
  wall_samples: 3          # (int) heights along each boundary pixel's ray tested against the prism (>= 2)
  top_spacing: 0.001       # (float) grid spacing of the model's top-face samples (m)
  max_top_samples: 160     # (int) cap on top-face samples (subsampled evenly)
  max_boundary_pixels: 150 # (int) cap on mask-boundary pixels used for containment
  yaw_starts: 8            # (int) yaw values tried across one symmetry period before refining
  coverage_weight: 1.0     # (float) weight of "every model top sample is seen or occluded"
  top_weight: 0.5          # (float) weight of "top-surface depth points lie on the ring, not in the hole"
  robust_scale: 0.0008     # (float) soft-L1 scale of the fit residuals (m)
  max_evaluations: 120     # (int) cost evaluations per refinement (least_squares max_nfev)
  occluder_margin: 0.003   # (float) a pixel whose depth is this much nearer than the top plane occludes it (m)
tool:
  jaw_length: 0.013        # (float) jaw pivot to jaw tip along the shaft (m)
  tip_offset: 0.0012       # (float) the jaw tip beyond the depth cloud's 1st percentile along the shaft (m; benchmarks/bench_tool_pivot.py)
  shaft_radius: 0.0035     # (float) shaft radius, to move the surface points' line onto the axis (m)
  tip_search_length: 0.015 # (float) tip_beyond_mask: how far past the mask's end along the shaft the depth is followed (m)
  tip_search_radius: 0.005 # (float) tip_beyond_mask: a depth reading this near the shaft's axis counts as the tool (m)
  tip_search_gap: 0.002    # (float) tip_beyond_mask: the run of readings along the shaft ends at a gap over this (m)
  followed_tip_offset: 0.0008 # (float) tip_beyond_mask: the jaw tip beyond the followed cloud's 1st percentile (m; benchmarks/bench_tool_pivot.py)
  min_points: 30           # (int) fewer valid depth points: invalid tool pose
  submerged_below: 0.012   # (float) a lowest visible point under this world height may be the liquid line (m)
  outlier_neighbors: 16    # (int) open3d statistical outlier removal: neighbours
  outlier_std: 2.0         # (float) open3d statistical outlier removal: std ratio
  min_elongation: 2.0      # (float) sqrt of the largest / second eigenvalue of the cloud below which no shaft axis is trusted (3: 43 of 91 tools valid, p95 4.6 mm; 2: 73, p95 6.6 mm)
confidence:
  pixels_scale: 150.0      # (float) mask pixels at which the support term reaches 63 %
  residual_scale: 0.0015   # (float) RMS fit residual (m) at which the fit term falls to 37 %
  prior_factor: 0.5        # (float) multiplier when the height came from the board prior, not depth
  submerged_factor: 0.5    # (float) multiplier for a tool whose tip may be under the liquid
models:
  peg_hex: {sides: 6, outer_circumradius: 0.011, inner_circumradius: 0.005, height: 0.012}    # (model) hexagonal ring
  peg_tri: {sides: 3, outer_circumradius: 0.01375, inner_circumradius: 0.008, height: 0.012}  # (model) triangular ring (1.25x outer, 1.6x hole)
  pole: {sides: 0, outer_circumradius: 0.0025, inner_circumradius: 0.0, height: 0.035}        # (model) cylinder; sides 0 = circle
