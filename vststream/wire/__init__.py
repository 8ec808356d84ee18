"""vststream.wire"""
