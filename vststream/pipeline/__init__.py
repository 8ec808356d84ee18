"""vststream.pipeline"""
