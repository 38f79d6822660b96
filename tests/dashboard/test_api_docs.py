"""The API docs page works on a host without internet: Swagger UI comes from the service itself."""

from __future__ import annotations

from urllib.parse import urlparse


def test_api_docs_render_with_the_internet_cut_off(page_factory, service):
    p = page_factory(role=None)
    outside: list[str] = []
    local = urlparse(service.url).netloc

    def only_local(route):
        if urlparse(route.request.url).netloc == local:
            route.continue_()
        else:                                   # what a mast without internet does to a CDN request
            outside.append(route.request.url)
            route.abort()

    p.context.route("**/*", only_local)
    p.page.goto(f"{service.url}/api/v1/docs")
    # Swagger UI has fetched the OpenAPI document and drawn its operations
    p.page.wait_for_selector(".swagger-ui .info .title", timeout=15000)
    assert "pantilt" in p.page.inner_text(".swagger-ui .info .title")
    p.page.wait_for_selector(".opblock-summary-path[data-path='/api/v1/heads/{head_id}/move']", timeout=15000)
    assert outside == [], f"the docs page reached outside the service: {outside}"
    assert p.errors == [], p.errors
