"""Python clients for the service (HTTP and gRPC), landing with the service issue."""
