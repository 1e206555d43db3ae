"""Code generation: CasADi kernels -> C99 through jinja2 templates, compiled, written atomically."""
