"""The ``nr2`` command line: engine commands, the service, and the HTTP client."""
