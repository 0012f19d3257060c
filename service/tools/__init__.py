"""The service's tools, apart from the server: ``rice client`` / ``demo`` (``client_cli``), ``rice loadtest``
(``loadtest``), ``rice bench-service`` (``bench``) and ``rice bag`` (``bag_cli``). They talk to a server
like any client does (and start one on loopback where they measure it); nothing in the server imports them."""
