"""Identities of a secure run: certificates per role (:mod:`.certs`) and the Zenoh TLS and access-control
configuration generated from the roles (:mod:`.acl`)."""
