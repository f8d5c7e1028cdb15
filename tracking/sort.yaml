# SORT with presence confidence: defaults for tracking pegs and instruments in turbulent blood.
# Loaded into tracking.sort.SortConfig (unknown keys are rejected). SORT's published settings
# are max_age: 1, min_hits: 3, iou_threshold: 0.3, presence: false.
max_age: 10          # (int) frames a track survives without a matched detection (a peg under blood)
min_hits: 3          # (int) consecutive matches before a track is reported
iou_threshold: 0.3   # (float) minimum IoU between a detection and a predicted box to match them
presence: true       # (bool) confirm tracks and report coasting ones by presence confidence
presence_rule: count # (str) "count": matched frames in the window; "score": evidence -ln(1 - score) per match
presence_window: 10  # (int) frames the presence confidence looks back over (1-64)
presence_evidence: 2.3   # (float) score rule: evidence (nats) to confirm / keep reporting (one 0.9 detection)
presence_miss_cost: 0.5  # (float) score rule: evidence a missed frame takes away
presence_min: 5      # (int) count rule: matches within the window to confirm a track and keep reporting it
report_box: filter   # (str) a matched track's box: "filter" (Kalman state, SORT's) or "detection" (its matched box)
on_invalid: raise    # (str) bad detection rows: "raise" a ValueError, or "drop" and count them
kalman: vectorised   # (str) "vectorised" (batched numpy) or "filterpy" (one KalmanFilter per track)
solver: auto         # (str) assignment solver: "auto" (lap if installed), "lap" or "scipy"
