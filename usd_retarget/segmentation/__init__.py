"""Near-rigid segmentation (Lee, Wang & Chen 2006), the segment match between bodies, carrying segments over a correspondence.

  segment      segment(), the frames it looks at, the METHODS registry and the Lee-Wang-Chen method
  partition    the Segmentation result: made from face labels, validated, its residuals, scoring
  match        matching target segments to source segments (SegmentMatch, box_positions)
  carry        the source's segments carried onto the target; tiny segments merged into neighbours
  graph        the face graph and labellings on it (pieces, adjacency, connectedness)
  deformation  the deformation measure of adjacent triangle pairs
  moments      rigid fits from additive per-vertex moments
"""
