"""Near-rigid segmentation (Lee, Wang & Chen 2006), the segment match between bodies, carrying segments over a correspondence."""
