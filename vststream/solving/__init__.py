"""vststream.solving"""
