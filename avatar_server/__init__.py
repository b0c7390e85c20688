"""avatar-server: drive full H-Anim humanoids from four 6-DoF trackers.

The pure core (transforms, skeleton, calibration, solvers, codecs) lives in
modules that import only numpy, msgpack and the standard library.
"""

__version__ = "0.1.0"
