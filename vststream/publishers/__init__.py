"""vststream.publishers"""
