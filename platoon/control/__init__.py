"""Control: the robot models, the tracking problem, the hybrid MPC, the follower and the leader (pure)."""
