# The burn tracker (asap eval burns --track): tracking/sort.yaml's settings but for the keys
# below (loaded into tracking.sort.SortConfig; keys left out take its defaults).
# A burn the grasper carries away speeds up by ~4 px/frame^2 in the image; at SORT's 0.5 the
# prediction fell behind and the burn came back under a new id (dev seed 2301, sequence 31).
# Chosen on dev seeds 2300 + 2301 (60 debridements; sequences without an identity switch):
# centre_accel_px 0.5 -> 56/60, 2 or 3 -> 58/60, 5 -> 57/60, 8 -> 55/60. On held-out seeds
# 2401 (fresh) + 2302 it gains nothing measurable: 72/80 as with 0.5 (docs/skin.md).
centre_accel_px: 3.0
# ByteTrack's second round (low_below: 0.25, the detector at 0.1): dev 57/60 (MOTA 0.964 ->
# 0.969), held-out 73/80 alone, 74/80 with centre_accel_px 3; not chosen on dev: left off.
low_below: 0.0
# Recovery by last observation (OC-SORT's OCR, tracking/sort.py) with a long max_age: a burn the
# grasper lifts is hidden or scored under 0.25 for up to ~55 frames (3.7 s at 15 fps) while it
# barely moves, and the coasting prediction runs off meanwhile. Chosen on dev seed 2403 (40
# debridements; sequences without an identity switch): off 36/40; recover_iou 0.05, 0.1 or 0.15
# with max_age 60 or 90: 39/40; 0.3: 38/40; max_age 30: 38/40. Burns never overlap one another,
# so a loose IoU gate against the last seen box cannot take another burn's detection.
# Then once on fresh seeds 2404 + 2405: 80/80 (Wilson 0.95-1.00) against 74/80 without it.
max_age: 60
recover_iou: 0.1
