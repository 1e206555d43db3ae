"""Numbers without CasADi: truncated Taylor series and expression trees evaluated with numpy."""
