"""Small runnable examples of the public pieces."""
