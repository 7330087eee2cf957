"""Robot descriptions written by the project, and the kinematics that go with them."""
