# SORT with presence confidence: defaults for tracking pegs and instruments in turbulent blood.
# Loaded into tracking.sort.SortConfig (unknown keys are rejected). SORT's published settings
# are max_age: 1, min_hits: 3, iou_threshold: 0.3, presence: false.
max_age: 10          # (int) frames a track survives without a matched detection (a peg under blood)
min_hits: 3          # (int) consecutive matches before a track is reported
iou_threshold: 0.3   # (float) minimum IoU between a detection and a predicted box to match them
presence: true       # (bool) confirm tracks and report coasting ones by presence confidence
presence_window: 10  # (int) frames the presence confidence looks back over (1-64)
presence_min: 5      # (int) matches within the window to confirm a track and keep reporting it
on_invalid: raise    # (str) bad detection rows: "raise" a ValueError, or "drop" and count them
kalman: vectorised   # (str) "vectorised" (batched numpy) or "filterpy" (one KalmanFilter per track)
solver: auto         # (str) assignment solver: "auto" (lap if installed), "lap" or "scipy"
