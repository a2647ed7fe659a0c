"""Driving cycles: the shipped ones, CSV loading and batching, the driver's Markov model and the
random cycles generated from it. Private modules; the API is ``hevjax``.
"""
