"""Analysis pipelines: harmonic analysis, identification of T, the HHC/tracking controller."""
