"""Capture processes that publish RgbdFrame: OpenNI2 devices, recordings, synthetic scenes."""
