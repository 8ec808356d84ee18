"""vststream.calibration"""
