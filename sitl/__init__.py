"""Software-in-the-loop plant that plays the Quanser QBall2 (run as ``qfc sitl``)."""
