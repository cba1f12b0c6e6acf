"""mgslam: monocular Gaussian SLAM with language-extended loop closure."""

__version__ = "0.1.0"
