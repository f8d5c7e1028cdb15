# False-positive filters (vision/filters.py). Per class: min_score (float) score threshold;
# in_roi (bool) must the box centre lie in the board ROI spanned by the poles; aspect
# ([float, float] or null) allowed box width/height range, exclusive (the paper: 0.5 < a < 1.5);
# exclusive (bool) its objects never overlap one another, so of two of its boxes overlapping by
# IoU > exclusive_iou the lower-scoring is removed (the overlap filter).
peg:
  min_score: 0.25     # (float)
  in_roi: true        # (bool)
  aspect: [0.5, 1.5]  # (tuple[float, float] | None)
  exclusive: false    # (bool) a carried ring passes over seated ones
pole:
  min_score: 0.25     # (float)
  in_roi: true        # (bool)
  aspect: null        # (tuple[float, float] | None) poles seen at a tilt are long and thin
  exclusive: true     # (bool) poles stand 3.4 cm apart
tool:
  min_score: 0.25     # (float)
  in_roi: false       # (bool) tools reach in from outside the board
  aspect: null        # (tuple[float, float] | None)
  exclusive: false    # (bool) two jaws may cross
roi_min_score: 0.5    # (float) poles trusted to span the ROI
roi_min_poles: 4      # (int) fewer confident poles: no ROI, the area filter passes everything
roi_margin: 0.12      # (float) ROI growth as a fraction of its larger side
roi_isolation: 3.0    # (float) a pole is ignored if its nearest pole is > this x the median spacing
exclusive_iou: 0.3    # (float) overlap filter: above this IoU two boxes of an exclusive class are one object
