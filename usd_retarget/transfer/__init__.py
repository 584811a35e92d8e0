"""Deformation transfer (Sumner & Popović 2004) through marker pairs.

  correspondence        the §5 correspondence: CorrespondenceOptions, Correspondence, compute_correspondence, its cache key
  deformation_transfer  the §4 transfer of every frame: TransferSystem, transfer_animation, global placement, metrics
  gradients             deformation gradients (fourth-vertex construction), their sparse matrix, the SPD factorisation
  markers               marker pairs: reading, pairing by name, checking
"""
