# SORT with presence confidence: defaults for tracking pegs and instruments in turbulent blood.
# Loaded into tracking.sort.SortConfig (unknown keys are rejected). SORT's published settings
# are max_age: 1, min_hits: 3, iou_threshold: 0.3, presence: false. Measurements behind these
# defaults: docs/tracking.md ("Presence confidence").
max_age: 10          # (int) frames a track survives without a matched detection (a peg under blood)
min_hits: 3          # (int) presence off or count rule: consecutive matches before a track is reported
iou_threshold: 0.3   # (float) minimum IoU between a detection and a predicted box to match them
presence: true       # (bool) confirm tracks by presence confidence (and report coasting ones, coast_report)
presence_rule: score # (str) "score": evidence -ln(1 - score) per match; "count": matched frames in the window
presence_window: 10  # (int) frames the presence confidence looks back over (1-64)
presence_evidence: 1.6   # (float) score rule: evidence (nats) to confirm / keep reporting (one 0.8 detection)
presence_miss_cost: 0.5  # (float) score rule: evidence a missed frame takes away
presence_min: 5      # (int) count rule: matches within the window to confirm a track and keep reporting it
report_box: detection # (str) a matched track's box: "detection" (its matched box) or "filter" (Kalman state, SORT's)
coast_report: 0      # (int) presence on: frames a confirmed track is still reported while coasting (0: never, as SORT)
low_below: 0.0       # (float) ByteTrack: detections below this score only extend confirmed tracks (0: off)
low_iou: 0.5         # (float) ... and only at this IoU or more
recover_iou: 0.0     # (float) OC-SORT recovery: IoU of an unmatched track's last seen box with a leftover detection (0: off)
centre_accel_px: 0.5 # (float) Kalman white-noise acceleration of the box centre, px/frame^2 (pegs move slowly)
on_invalid: raise    # (str) bad detection rows: "raise" a ValueError, or "drop" and count them
kalman: vectorised   # (str) "vectorised" (batched numpy) or "filterpy" (one KalmanFilter per track)
solver: auto         # (str) assignment solver: "auto" (lap if installed), "lap" or "scipy"
