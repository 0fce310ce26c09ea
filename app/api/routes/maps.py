"""Maps: create, list, delete, import a map_server map (YAML + image), the grid as PNG, map_server export."""

from __future__ import annotations

import tempfile
from pathlib import Path
from typing import Annotated

import cv2
from fastapi import APIRouter, File, Form, Request, Response, UploadFile
from sqlalchemy.orm import Session

from app.api.common import ApiError, MapCreate, MapOut, error_responses
from app.api.deps import API, Admin, Reader, ServiceDep, SessionDep, check_map_access, find_map, scope_map_id
from app.api.forward import owned
from app.auth import Principal
from app.db import store
from app.db.models import MapRow
from engine.errors import MapFormatError
from engine.occupancy.mapio import MapMode, OccupancyMap, cells_to_image

router = APIRouter(prefix=f"{API}/maps", tags=["maps"])
MAX_UPLOAD = 64 * 1024 * 1024


def map_out(db: Session, row: MapRow) -> MapOut:
    return MapOut(
        id=row.id,
        name=row.name,
        description=row.description,
        frame_id=row.frame_id,
        resolution=row.resolution,
        origin=[row.origin_x, row.origin_y, row.origin_yaw],
        width=row.width,
        height=row.height,
        has_grid=row.cells is not None,
        landmarks=store.count_confirmed_landmarks(db, row.id),
        created_at=row.created_at,
        updated_at=row.updated_at,
    )


@router.get("", response_model=list[MapOut], responses=error_responses())
def list_maps(db: SessionDep, p: Reader) -> list[MapOut]:
    return [map_out(db, r) for r in store.list_maps(db, scope_map_id(p))]


@router.post("", response_model=MapOut, status_code=201, responses=error_responses(409))
def create_map(body: MapCreate, db: SessionDep, _p: Admin) -> MapOut:
    if store.map_by_name(db, body.name) is not None:
        raise ApiError(409, "conflict", f"a map named {body.name!r} exists already")
    row = store.add_map(db, body.name, body.description)
    db.commit()
    return map_out(db, row)


def _read_upload(upload: UploadFile, what: str) -> bytes:
    data = upload.file.read(MAX_UPLOAD + 1)
    if len(data) > MAX_UPLOAD:
        raise ApiError(413, "too_large", f"{what} is larger than {MAX_UPLOAD // (1024 * 1024)} MiB")
    if not data:
        raise ApiError(400, "invalid_input", f"{what} is empty")
    return data


def parse_map_upload(yaml_bytes: bytes, image_bytes: bytes, image_name: str) -> OccupancyMap:
    """A map_server YAML + image, read exactly as Nav2 would (through the engine's loader)."""
    import yaml

    try:
        meta = yaml.safe_load(yaml_bytes.decode("utf-8"))
    except (UnicodeDecodeError, yaml.YAMLError) as exc:
        raise ApiError(400, "invalid_input", f"map YAML cannot be parsed: {exc}") from exc
    if not isinstance(meta, dict):
        raise ApiError(400, "invalid_input", "map YAML must be a mapping (map_server format)")
    suffix = Path(image_name or str(meta.get("image", "map.pgm"))).suffix or ".pgm"
    with tempfile.TemporaryDirectory() as tmp:
        img = Path(tmp) / f"map{suffix}"
        img.write_bytes(image_bytes)
        meta["image"] = img.name
        y = Path(tmp) / "map.yaml"
        y.write_text(yaml.safe_dump(meta))
        try:
            return OccupancyMap.load(y)
        except MapFormatError as exc:
            raise ApiError(400, "invalid_map", str(exc).replace(str(Path(tmp)) + "/", "")) from exc


@router.post(
    "/import",
    response_model=MapOut,
    status_code=201,
    summary="Import a map_server map (YAML + image); replaces the grid of an existing map of that name",
    responses=error_responses(400, 413),
)
def import_map(
    *,
    name: Annotated[str, Form(min_length=1, max_length=120)],
    yaml_file: Annotated[UploadFile, File(alias="yaml", description="map_server YAML")],
    image: Annotated[UploadFile, File(description="the PGM/PNG image the YAML names")],
    description: Annotated[str, Form()] = "",
    db: SessionDep,
    _p: Admin,
    svc: ServiceDep,
) -> MapOut:
    grid = parse_map_upload(_read_upload(yaml_file, "yaml"), _read_upload(image, "image"), image.filename or "")
    row = store.import_map_grid(db, name, grid, description)
    db.commit()
    svc.map_grid_changed(row.id, grid)
    return map_out(db, row)


@router.get("/{map_ref}", response_model=MapOut, responses=error_responses(404))
def get_map(map_ref: str, db: SessionDep, p: Reader) -> MapOut:
    row = find_map(db, map_ref)
    check_map_access(p, row.id)
    return map_out(db, row)


@router.delete("/{map_ref}", status_code=204, responses=error_responses(404, 409, 503))
async def delete_map(map_ref: str, svc: ServiceDep, _p: Admin, request: Request) -> Response:
    """Delete a map with everything on it, unless robots stream to it (409). A map whose engine another replica
    owns is deleted by that replica (the request is forwarded): it knows its robots."""

    def work() -> None:
        with svc.sessions() as db:
            row = find_map(db, map_ref)
            map_id, name = row.id, row.name
        busy = svc.delete_map(map_id)  # under the map's gate (exclusive of a robot's hello)
        if busy:
            raise ApiError(409, "conflict", f"robots {busy} are streaming to map {name!r}; stop them first")
        svc.keys.invalidate()  # its map-scoped keys went with it

    forwarded = await owned(request, work)
    if isinstance(forwarded, Response):  # the owner's answer
        if forwarded.status_code == 204:
            svc.keys.invalidate()  # here too: the map's scoped keys went with it
        return forwarded
    return Response(status_code=204)


def _grid(row: MapRow) -> OccupancyMap:
    grid = store.map_from_row(row)
    if grid is None:
        raise ApiError(
            404, "no_grid", f"map {row.name!r} has no occupancy grid yet: import one (POST /api/v1/maps/import)"
        )
    return grid


def _readable_grid(db: Session, map_ref: str, p: Principal) -> OccupancyMap:
    """The grid of map ``map_ref`` for a key that may see it (404 without one)."""
    row = find_map(db, map_ref)
    check_map_access(p, row.id)
    return _grid(row)


@router.get(
    "/{map_ref}/occupancy.png",
    responses={200: {"content": {"image/png": {}}}, **error_responses(404)},
    response_class=Response,
    summary="The occupancy grid as a PNG (north up: row 0 of the image is the top of the map)",
)
def occupancy_png(map_ref: str, db: SessionDep, p: Reader) -> Response:
    grid = _readable_grid(db, map_ref, p)
    img = cells_to_image(grid.data, MapMode.TRINARY, grid.occupied_thresh, grid.free_thresh)
    _ok, buf = cv2.imencode(".png", img)
    return Response(buf.tobytes(), media_type="image/png")


@router.get(
    "/{map_ref}/export/map.yaml",
    response_class=Response,
    responses={200: {"content": {"text/yaml": {}}}, **error_responses(404)},
    summary="map_server YAML (its image: export/map.pgm)",
)
def export_yaml(map_ref: str, db: SessionDep, p: Reader) -> Response:
    grid = _readable_grid(db, map_ref, p)
    with tempfile.TemporaryDirectory() as tmp:
        y = grid.save(Path(tmp) / "map")
        return Response(y.read_text(), media_type="text/yaml")


@router.get(
    "/{map_ref}/export/map.pgm",
    response_class=Response,
    responses={200: {"content": {"image/x-portable-graymap": {}}}, **error_responses(404)},
)
def export_pgm(map_ref: str, db: SessionDep, p: Reader) -> Response:
    grid = _readable_grid(db, map_ref, p)
    with tempfile.TemporaryDirectory() as tmp:
        grid.save(Path(tmp) / "map")
        return Response((Path(tmp) / "map.pgm").read_bytes(), media_type="image/x-portable-graymap")
