"""The fleet front's ``POST /registrations``: a registration run on heads ``<site>:<head>`` of any hosts.

The host's body (``RegistrationsIn``) with fleet ids; the heads are split per site and each site is sent
its part as its admin command ``register`` over MQTT (:mod:`pantilt_service.mqtt.admin`), all sites at
once. The answer is a host's (``{"heads": [...]}``, fleet ids, in the order asked) with each site's own
answer beside it (``"sites"``); when no site started anything, the answer is the first site's refusal
(its status and body, ``"sites"`` beside). A site that refused as a whole (offline, not answering, its heads
unknown there) refuses each of its heads with its reason, the others' runs go ahead. The runs' progress
comes back as their hosts' events on the front's event stream (``type: calibration``, ``run``).
"""

from __future__ import annotations

import asyncio

from fastapi import APIRouter, status
from fastapi.responses import JSONResponse
from pydantic import BaseModel

from ..core.errors import ConfigError, PanTiltError
from ..edge.error_table import error_body, wire
from ..edge.who import AdminDep
from ..schemas import ERRORS, HeadRegistrationOut, RegistrationsIn
from .directory import FleetDirectory


class SiteRegistrationOut(BaseModel):
    site: str
    status: int
    heads: list[str]
    body: dict | list | None = None


class FleetRegistrationsOut(BaseModel):
    heads: list[HeadRegistrationOut]
    sites: list[SiteRegistrationOut]


def registrations_router(directory: FleetDirectory) -> APIRouter:
    r = APIRouter(tags=["calibrations"])

    @r.post("/registrations", status_code=status.HTTP_202_ACCEPTED, response_model=FleetRegistrationsOut,
            responses=ERRORS, summary="start a registration run on each head, on any hosts: each site is sent "
                                      "its heads (its admin command register over MQTT) and answers for them")
    async def start_registrations(body: RegistrationsIn, who: AdminDep):
        per_site: dict[str, list[str]] = {}
        for fid in body.heads:
            site, head = directory.split(fid)     # an unknown head refuses the whole request, nothing sent
            if head in per_site.get(site, ()):
                raise ConfigError(f"head {fid} is named twice: name each head once", "heads")
            per_site.setdefault(site, []).append(head)
        options = body.model_dump(exclude={"heads"}, exclude_none=True)

        async def ask(site: str, heads: list[str]):
            try:
                return await directory.admin_command(site, "register", {"heads": heads, **options}, who=who.name)
            except PanTiltError as e:
                kind, refusal = error_body(e)
                return wire(kind).http, refusal

        answers = await asyncio.gather(*(ask(s, hs) for s, hs in per_site.items()))
        by_head, sites = {}, []
        for (site, heads), (code, reply) in zip(per_site.items(), answers):
            sites.append({"site": site, "status": code, "heads": [f"{site}:{h}" for h in heads], "body": reply})
            parts = reply.get("heads") if code < 300 and isinstance(reply, dict) else None
            if isinstance(parts, list):
                for part in parts:
                    if isinstance(part, dict) and part.get("head") in heads:
                        by_head[f"{site}:{part['head']}"] = {**part, "head": f"{site}:{part['head']}"}
            why = reply if isinstance(reply, dict) else {}
            for h in heads:   # what the site did not answer for, it refused
                by_head.setdefault(f"{site}:{h}", {
                    "head": f"{site}:{h}", "accepted": False, "run": None,
                    "error": str(why.get("error") or "protocol"),
                    "detail": str(why.get("detail") or f"site {site} answered {code} without this head")})
        if all(site["status"] >= 300 for site in sites) and isinstance(sites[0]["body"], dict):
            # nothing started anywhere: the first site's refusal, as its host would answer it
            return JSONResponse({**sites[0]["body"], "sites": sites}, status_code=sites[0]["status"])
        return {"heads": [by_head[fid] for fid in body.heads], "sites": sites}

    return r
