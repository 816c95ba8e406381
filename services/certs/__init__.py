"""cofuse certs: the CA, certificates, credentials and Zenoh configs of a locked-down deployment."""
