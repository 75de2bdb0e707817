"""Safe parsing of untrusted XML (ELAN files from users).

defusedxml refuses DTDs, entity declarations and external references, so
entity-expansion ("billion laughs") and external-entity attacks fail before any
expansion happens. Every failure becomes an :class:`~lsfcorpus.errors.InputError`.
"""

from __future__ import annotations

import xml.etree.ElementTree as ET
from pathlib import Path

import defusedxml
import defusedxml.ElementTree as DET

from lsfcorpus.errors import InputError

__all__ = ["parse_xml_safely"]


def parse_xml_safely(path: str | Path) -> ET.ElementTree:
    """Parse the XML file at ``path``, forbidding DTDs, entities and external references.

    Raises
    ------
    InputError
        If the file is missing or unreadable, declares a DTD or entities, or is
        malformed (the message names the line and column).
    """
    path = Path(path)
    try:
        with open(path, "rb") as fh:
            return DET.parse(fh, forbid_dtd=True, forbid_entities=True, forbid_external=True)
    except FileNotFoundError:
        raise InputError(path, None, "no such file", "check the path") from None
    except OSError as exc:
        raise InputError(path, None, f"cannot read the file ({exc.strerror})",
                         "check the path and permissions") from None
    except (defusedxml.DTDForbidden, defusedxml.EntitiesForbidden,
            defusedxml.ExternalReferenceForbidden) as exc:
        raise InputError(path, "XML", f"refused unsafe XML: {type(exc).__name__} ({exc})",
                         "save the file again from ELAN; annotation files need no DTD or "
                         "entity declarations") from None
    except (LookupError, ValueError) as exc:  # unknown encoding in the XML declaration
        raise InputError(path, "XML declaration", f"unsupported encoding ({exc})",
                         "save the file as UTF-8 (ELAN does)") from None
    except ET.ParseError as exc:
        line, col = getattr(exc, "position", (None, None))
        raise InputError(path, f"line {line}, column {col}",
                         f"malformed XML ({exc})",
                         "repair the file (open and save it in ELAN) or restore a backup") from None
