"""vststream.sim"""
