"""The vehicle model: configuration, data, maps, parameters, interpolation, the powertrain step,
the study's metrics and the model-validation figures. Private modules; the API is ``hevjax``.
"""
