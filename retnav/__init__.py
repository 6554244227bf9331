"""retnav: autonomous needle navigation in retinal microsurgery, in simulation."""
__version__ = "0.1.0"
