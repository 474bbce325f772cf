"""Camera maths: the camera model, DLT, multi-view triangulation and tracking.

Pure numpy/scipy, no I/O. Equation numbers in comments refer to the paper (docs/cameras.md):
eq. 1-4 the camera model, eq. 12-18 the LS and RLS fusion.
"""
