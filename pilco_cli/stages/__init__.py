"""One module per ``pilco`` command; :mod:`pilco_cli.app` only parses options and calls them."""
