"""`python -m geact_cli ...`: the `geact` command (recipes start their training children this way)."""

from geact_cli import app

app()
