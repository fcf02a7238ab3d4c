"""The problem: the robot model, the chain, the leader's paths, the reference, the layout (pure)."""
