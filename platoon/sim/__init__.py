"""The simulated lab: the camera model and the pymunk world.

Importing this package loads nothing heavy: ``platoon.sim.world`` (pymunk) is imported only by
whoever needs the world.  The one-process loop that was here is gone: ``platoon demo`` and the
one-process engine (``agents.local``) run the real nodes, camera and all.
"""
