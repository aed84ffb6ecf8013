//! Sans-IO link session state machines, driven by an injected clock.
