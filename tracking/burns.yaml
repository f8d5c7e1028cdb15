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
