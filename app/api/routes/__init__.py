"""Route modules; each is thin: parse, call one service function, map the result."""
