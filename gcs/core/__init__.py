"""The pure control core: numpy and the standard library only, no I/O, no clocks.

Every function is vectorised over the fleet (and over edges where it reads the
network). Shapes, units and the paper's equation numbers are in each docstring.
"""
