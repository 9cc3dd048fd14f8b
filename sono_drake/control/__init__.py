"""Pure control laws (numpy only, no Drake): hybrid_force_position.py."""
