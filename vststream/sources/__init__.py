"""vststream.sources"""
