"""The jinja2 templates of the generated files, installed as the package ``fxtgen.templates``
(see fxtgen/templating.py); no code."""
