"""vststream.labeling"""
