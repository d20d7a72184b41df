"""Correspondence by registration (``gencorres.registration``): non-rigid ARAP ICP
(``arap``), template fitting guided by the implicit generator's latent lines with the
kNN-graph fallback (``guided``), ZoomOut refinement of maps (``spectral``), and the
consensus of a collection's maps through the other shapes (``synchronize``)."""
