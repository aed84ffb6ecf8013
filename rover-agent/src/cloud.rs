//! Cloud building on the rover: depth + intrinsics to the compact wire form.
