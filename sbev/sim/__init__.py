"""SynthRoute: a synthetic stereo driving world written as Virtual KITTI 2 drives.

A route (real, procedural or from a file) is the centreline; the world around it is generated
from a seed and is the same for every weather and vehicle. Frames are rendered by column ray
marching through a 2.5-D grid of the world around the vehicle (:mod:`sbev.sim.render`).
"""
