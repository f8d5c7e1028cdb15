# The burn tracker (asap eval burns --track): tracking/sort.yaml's settings but for the keys
# below (loaded into tracking.sort.SortConfig; keys left out take its defaults). Measured on dev
# seeds, checked on fresh ones: docs/skin.md ("Burn identities").
low_below: 0.25      # ByteTrack's second round: detections scoring 0.1-0.25 only extend confirmed tracks
low_iou: 0.5         # ... at this IoU or more with the track's predicted box
