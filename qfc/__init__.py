"""qfc: fault-tolerant flight-controller companion for the Quanser QBall2.

Data path: plant (sitl/) -> wire (qfc.wire) -> loop (qfc.loop) -> observer (qfc.observers) ->
controllers (qfc.controllers) -> allocation (qfc.allocation) -> wire.
"""

__version__ = "0.1.0"
