"""The certificates of a locked-down deployment: a CA and the router's TLS certificate signed by it.

Zenoh's TLS (rustls) refuses a certificate with CA:TRUE as a server's leaf (NOTES), so the router
gets a leaf (basicConstraints CA:FALSE, serverAuth) whose subject alternative names are every
name and address the clients dial. Keys are ECDSA P-256. The CA's private key is not kept: it
signs the router's certificate and is gone, so nothing on disk can issue another certificate;
`cofuse certs` again writes a fresh set.
"""

from __future__ import annotations

import datetime
import ipaddress
from dataclasses import dataclass

from cryptography import x509
from cryptography.hazmat.primitives import hashes, serialization
from cryptography.hazmat.primitives.asymmetric import ec
from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID

ORGANIZATION = "cofuse"
# Clients on the router's own machine always dial one of these.
LOCAL_NAMES = ("localhost", "127.0.0.1")


@dataclass(frozen=True)
class RouterCertificates:
    ca_pem: bytes
    router_pem: bytes
    router_key_pem: bytes


def _name(common_name: str) -> x509.Name:
    return x509.Name([x509.NameAttribute(NameOID.ORGANIZATION_NAME, ORGANIZATION),
                      x509.NameAttribute(NameOID.COMMON_NAME, common_name)])


def subject_alternative_names(hosts: list[str]) -> list[x509.GeneralName]:
    """localhost, 127.0.0.1 and `hosts` (IP addresses as such, anything else as a DNS name),
    each once."""
    names: list[x509.GeneralName] = []
    for host in dict.fromkeys([*LOCAL_NAMES, *hosts]):
        try:
            name: x509.GeneralName = x509.IPAddress(ipaddress.ip_address(host))
        except ValueError:
            name = x509.DNSName(host)
        if name not in names:
            names.append(name)
    return names


def router_certificates(hosts: list[str], days: int,
                        now: datetime.datetime | None = None) -> RouterCertificates:
    """A new CA and the router's leaf certificate for `hosts` (besides localhost, 127.0.0.1),
    valid for `days` from `now`."""
    now = now or datetime.datetime.now(datetime.timezone.utc)
    # A little slack before now, so a client whose clock is slightly behind accepts it at once.
    not_before, not_after = now - datetime.timedelta(minutes=5), now + datetime.timedelta(days=days)
    ca_key = ec.generate_private_key(ec.SECP256R1())
    ca_name = _name("cofuse CA")
    ca = (x509.CertificateBuilder()
          .subject_name(ca_name).issuer_name(ca_name)
          .public_key(ca_key.public_key()).serial_number(x509.random_serial_number())
          .not_valid_before(not_before).not_valid_after(not_after)
          .add_extension(x509.BasicConstraints(ca=True, path_length=0), critical=True)
          .add_extension(x509.KeyUsage(digital_signature=False, content_commitment=False,
                                       key_encipherment=False, data_encipherment=False,
                                       key_agreement=False, key_cert_sign=True, crl_sign=True,
                                       encipher_only=False, decipher_only=False), critical=True)
          .add_extension(x509.SubjectKeyIdentifier.from_public_key(ca_key.public_key()),
                         critical=False)
          .sign(ca_key, hashes.SHA256()))
    router_key = ec.generate_private_key(ec.SECP256R1())
    router = (x509.CertificateBuilder()
              .subject_name(_name("cofuse router")).issuer_name(ca_name)
              .public_key(router_key.public_key()).serial_number(x509.random_serial_number())
              .not_valid_before(not_before).not_valid_after(not_after)
              .add_extension(x509.BasicConstraints(ca=False, path_length=None), critical=True)
              .add_extension(x509.KeyUsage(digital_signature=True, content_commitment=False,
                                           key_encipherment=False, data_encipherment=False,
                                           key_agreement=False, key_cert_sign=False,
                                           crl_sign=False, encipher_only=False,
                                           decipher_only=False), critical=True)
              .add_extension(x509.ExtendedKeyUsage([ExtendedKeyUsageOID.SERVER_AUTH]),
                             critical=False)
              .add_extension(x509.SubjectAlternativeName(subject_alternative_names(hosts)),
                             critical=False)
              .add_extension(x509.SubjectKeyIdentifier.from_public_key(router_key.public_key()),
                             critical=False)
              .add_extension(x509.AuthorityKeyIdentifier.from_issuer_public_key(
                  ca_key.public_key()), critical=False)
              .sign(ca_key, hashes.SHA256()))
    pem = serialization.Encoding.PEM
    return RouterCertificates(
        ca_pem=ca.public_bytes(pem), router_pem=router.public_bytes(pem),
        router_key_pem=router_key.private_bytes(pem, serialization.PrivateFormat.PKCS8,
                                                serialization.NoEncryption()))
