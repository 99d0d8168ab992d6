"""A simulated NDI Polaris Vicra that speaks the Combined API on a pty or over TCP."""
