"""vststream.template"""
