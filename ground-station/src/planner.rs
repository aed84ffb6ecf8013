//! Steering planner: obstacles in the rover frame to a Twist command.
