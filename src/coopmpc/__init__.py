"""coopmpc: NMPC for cooperative manipulation."""
