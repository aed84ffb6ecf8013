//! Closed-loop simulator: worlds, a virtual D435 and rover kinematics.
