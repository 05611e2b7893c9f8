"""Security of a run: mutual TLS with a run's own CA (:mod:`.certs`) and, per role, the
access-control rules of every Zenoh session (:mod:`.acl`); everything importable from here."""

from deepteams.common.security.acl import *  # noqa: F403
from deepteams.common.security.acl import __all__ as _acl_all
from deepteams.common.security.certs import *  # noqa: F403
from deepteams.common.security.certs import __all__ as _certs_all

__all__ = [*_acl_all, *_certs_all]
