# The burn tracker (asap eval burns --track): tracking/sort.yaml's settings but for the keys
# below (loaded into tracking.sort.SortConfig; keys left out take its defaults). Chosen on dev
# seeds 2300 + 2301 (60 debridements), checked on fresh ones: docs/skin.md ("Burn identities").
# A burn the grasper carries away speeds up by ~4 px/frame^2 in the image; at SORT's 0.5 the
# prediction fell behind and the burn came back under a new id. Sequences without an identity
# switch on dev: 0.5 -> 56/60, 2 or 3 -> 58/60, 5 -> 57/60, 8 -> 55/60.
centre_accel_px: 3.0
# ByteTrack's second round (low_below: 0.25, the detector at 0.1) raised MOTA on dev (0.964 ->
# 0.972) but not identities (57/60 alone and with centre_accel_px 3): left off.
low_below: 0.0
