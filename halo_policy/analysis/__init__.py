"""Seeing inside the memory: drift (JSD against the expert), the k-versus-N toy study, retrieval
views, Grad-CAM-style attribution and a static HTML report (docs/analysis.md)."""
