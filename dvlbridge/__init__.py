"""dvlbridge: keep an AUV navigating when its Doppler velocity log loses beams."""

__version__ = "0.1.0"
