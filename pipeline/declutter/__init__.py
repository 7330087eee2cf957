"""Clearing a pile one grasp at a time (VGN's and GIGA's clutter-removal protocol) with a NeRF
kept up to date between grasps (Evo-NeRF): the pile's world, its capture, the NeRF's updates and
the round itself."""
