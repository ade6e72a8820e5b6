"""loopgap: which offline 3D-detection metric predicts closed-loop driving."""

__version__ = "0.1.0"
