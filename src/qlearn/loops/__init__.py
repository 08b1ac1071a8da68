"""Training loops: the only code that touches an environment API."""
