"""A private certificate authority for one deployment (docs/security.md): a CA, and certificates it signs for the
routers and for every client user, through the `cryptography` package.

Keys are ECDSA P-256. The CA key signs the deployment's certificates and is then dropped: nobody can issue another
certificate for this CA, and a new vehicle or a leaked key means a new `hfmpc secrets init`. Every certificate's
common name is the Zenoh user it belongs to, because the router's ACL matches a client by its username *and* its
certificate's common name. A certificate is valid for the TLS sides its holder takes: clients dial (clientAuth),
the ground router only listens (serverAuth), and the vehicle router does both.
"""
from __future__ import annotations

import datetime
import ipaddress
from collections.abc import Sequence
from dataclasses import dataclass

from cryptography import x509
from cryptography.hazmat.primitives import hashes, serialization
from cryptography.hazmat.primitives.asymmetric import ec
from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID

from hfmpc.common.errors import InputError

VALID_DAYS = 825        # the longest lifetime common TLS clients accept for a leaf certificate
CA_NAME = "hfmpc deployment CA"


@dataclass(frozen=True)
class Issued:
    """A certificate and its private key, both PEM."""
    certificate_pem: bytes
    key_pem: bytes


def _key() -> ec.EllipticCurvePrivateKey:
    return ec.generate_private_key(ec.SECP256R1())


def _key_pem(key: ec.EllipticCurvePrivateKey) -> bytes:
    return key.private_bytes(serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8,
                             serialization.NoEncryption())


def _name(common_name: str) -> x509.Name:
    return x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, common_name)])


def _builder(subject: x509.Name, issuer: x509.Name, public_key, now: datetime.datetime) -> x509.CertificateBuilder:
    return (x509.CertificateBuilder().subject_name(subject).issuer_name(issuer).public_key(public_key)
            .serial_number(x509.random_serial_number())
            .not_valid_before(now - datetime.timedelta(minutes=5))     # tolerate a little clock skew between hosts
            .not_valid_after(now + datetime.timedelta(days=VALID_DAYS)))


def alternative_names(hosts: Sequence[str], field: str = "host") -> list[x509.GeneralName]:
    """Each host as an IP address or a DNS name; raises InputError (naming `field`) for a host that is neither."""
    names: list[x509.GeneralName] = []
    for host in hosts:
        try:
            names.append(x509.IPAddress(ipaddress.ip_address(host)))
            continue
        except ValueError:
            pass
        labels = host.split(".")
        if not host or len(host) > 253 or not all(label and len(label) <= 63 and label.replace("-", "").isalnum()
                                                   and not label.startswith("-") for label in labels):
            raise InputError(field, host, "is neither an IP address nor a DNS name")
        names.append(x509.DNSName(host))
    return names


class CertificateAuthority:
    """A fresh CA; `issue` signs leaf certificates until the object is dropped (the key is never written)."""

    def __init__(self, name: str = CA_NAME):
        self._key = _key()
        self._now = datetime.datetime.now(datetime.timezone.utc)
        self._name = _name(name)
        self.certificate = (_builder(self._name, self._name, self._key.public_key(), self._now)
                            .add_extension(x509.BasicConstraints(ca=True, path_length=0), critical=True)
                            .add_extension(x509.KeyUsage(digital_signature=False, content_commitment=False,
                                                         key_encipherment=False, data_encipherment=False,
                                                         key_agreement=False, key_cert_sign=True, crl_sign=True,
                                                         encipher_only=False, decipher_only=False), critical=True)
                            .sign(self._key, hashes.SHA256()))

    @property
    def certificate_pem(self) -> bytes:
        return self.certificate.public_bytes(serialization.Encoding.PEM)

    def issue(self, common_name: str, hosts: Sequence[str] = (), *, dials: bool = True) -> Issued:
        """A certificate for `common_name`: with `hosts`, one that listens (serverAuth), its alternative names the
        addresses and names that clients dial; with `dials`, one that dials (clientAuth)."""
        if not hosts and not dials:
            raise InputError("certificate", common_name, "must be valid for listening, dialling or both")
        key = _key()
        usages = ([ExtendedKeyUsageOID.CLIENT_AUTH] if dials else []) + \
                 ([ExtendedKeyUsageOID.SERVER_AUTH] if hosts else [])
        builder = (_builder(_name(common_name), self._name, key.public_key(), self._now)
                   .add_extension(x509.BasicConstraints(ca=False, path_length=None), critical=True)
                   .add_extension(x509.KeyUsage(digital_signature=True, content_commitment=False,
                                                key_encipherment=False, data_encipherment=False,
                                                key_agreement=False, key_cert_sign=False, crl_sign=False,
                                                encipher_only=False, decipher_only=False), critical=True)
                   .add_extension(x509.ExtendedKeyUsage(usages), critical=False)
                   .add_extension(x509.AuthorityKeyIdentifier.from_issuer_public_key(self._key.public_key()),
                                  critical=False))
        if hosts:
            builder = builder.add_extension(x509.SubjectAlternativeName(alternative_names(hosts)), critical=False)
        certificate = builder.sign(self._key, hashes.SHA256())
        return Issued(certificate.public_bytes(serialization.Encoding.PEM), _key_pem(key))
