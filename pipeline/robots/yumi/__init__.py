"""The ABB YuMi (IRB 14000) with its smart grippers: tabulated kinematics, a generated URDF."""
