"""Deformation transfer (Sumner & Popović 2004) through marker pairs."""
