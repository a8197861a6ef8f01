openapi: 3.0.3
info:
  title: fleetrl
  version: 0.1.0
  description: |
    The fleetrl service: fleet snapshots in, rebalancing advice from the learned policy out to the
    operator's dispatcher. Every error is JSON `{"error": {"code", "message"}}` with a stable
    `code`. Write endpoints need `Authorization: Bearer <token>` (the scheme in any case) when
    the service has a token. Bodies are JSON objects (`Content-Type: application/json` when a
    content type is sent) up to `max_body_bytes`: a syntax error is 400 `malformed_json`; a body
    that is not an object (an array, a string), of the wrong shape, or with a value out of range
    (a number beyond f64, such as 1e309, included) 422 `invalid_field`. A request still waiting (for its body, or for the service) after `request_timeout_s` is answered 503 `timeout`; work under way (ingesting a snapshot, inference, loading a model) is not cut off mid-way and is answered when done.
    Snapshots (`POST /v1/snapshots`, `POST /v1/advice`) may instead be protobuf, a
    `fleetrl.v1.Snapshot` of `proto/fleetrl.proto` with `Content-Type: application/x-protobuf`
    (the same fields, meanings and limits; a body that does not decode is 400
    `malformed_protobuf`); the answer is then protobuf too when `Accept: application/x-protobuf`
    asks (`fleetrl.v1.SnapshotAccepted`, `fleetrl.v1.OnDemandAdvice`). Errors are JSON always.
servers:
  - url: http://localhost:8080
security: []
paths:
  /ui:
    get:
      summary: The live map page (one self-contained HTML file; no external script, style or font).
      description: |
        The city on a canvas: the road network's links (`network`), else the area's box and
        the recent request origins; the latest snapshot's free and occupied vehicles and
        waiting requests as points; the cells as a light overlay (V_t, R_t and the forecast on
        hover); the advice as arrows between cells, width by vehicles, colour by fate, with
        its vehicles, empty km and the dispatcher's answer; a slider over the latest advice (a shadow day's from its start); the
        live shadow days' wait with and without the policy. It fetches `GET /v1/area` and
        `GET /v1/map/network` once and polls `GET /v1/map?since=` every two seconds. A
        `Content-Security-Policy` lets it load nothing from elsewhere but the tiles of
        `map_tile_url`, when configured. Read-only, no token.
      responses:
        "200":
          description: The page.
          content:
            text/html:
              schema: {type: string}
  /v1/map:
    get:
      summary: What the map page shows now (no token; aggregates and positions, nothing a token protects).
      parameters:
        - name: since
          in: query
          required: false
          description: Only the history's advice with an interval after this one (what a page polling already has is not sent again).
          schema: {type: integer, format: int64, minimum: -9223372036854775808, maximum: 9223372036854775807}
      description: |
        Sent with an `ETag`; an ask with `If-None-Match` of that tag is answered 304 without a
        body while nothing changed (no snapshot, advice or fate since).
      responses:
        "200":
          description: The state.
          headers:
            ETag: {schema: {type: string}}
          content:
            application/json:
              schema: {$ref: "#/components/schemas/MapState"}
        "304":
          description: Not modified (`If-None-Match` matched the `ETag`).
        "422": {$ref: "#/components/responses/Error"}
  /v1/map/network:
    get:
      summary: The road network's geometry for the map (empty arrays without `network`).
      description: |
        Sent with an `ETag`; an ask with `If-None-Match` of that tag is answered 304 without a
        body, so a page fetches the streets once.
      responses:
        "200":
          description: The geometry.
          headers:
            ETag: {schema: {type: string}}
          content:
            application/json:
              schema: {$ref: "#/components/schemas/MapNetwork"}
        "304":
          description: Not modified (`If-None-Match` matched the `ETag`).
  /healthz:
    get:
      summary: Liveness.
      responses:
        "200":
          description: The process is up.
          content:
            application/json:
              schema: {$ref: "#/components/schemas/Status"}
  /readyz:
    get:
      summary: "Readiness; 503 while shutting down (draining) and while the audit log cannot be written (audit_log_unwritable: no advice is issued then)."
      responses:
        "200":
          description: Ready to serve.
          content:
            application/json:
              schema: {$ref: "#/components/schemas/Status"}
        "503": {$ref: "#/components/responses/Error"}
  /metrics:
    get:
      summary: Prometheus metrics (text exposition format 0.0.4).
      responses:
        "200":
          description: The metrics.
          content:
            text/plain:
              schema: {type: string}
  /v1/snapshots:
    post:
      summary: Ingest a fleet snapshot.
      description: |
        Updates V_t (free vehicles per cell, from this snapshot) and R_t (distinct requests seen
        waiting per cell over the current rebalance interval). Vehicles and requests outside the
        service area are accepted but not counted (`outside_area`). With the snapshot clock, the
        first snapshot of a new interval triggers that interval's advice (`advice_id`). When that
        decision's inference fails the answer is 500 `inference_failed` but the snapshot is
        taken, and the interval's next snapshot decides it again. A snapshot older than the
        latest one taken is refused with 409 `stale_snapshot` (on-demand advice, which keeps no
        state, takes any time).
      security: [{bearer: []}]
      requestBody:
        required: true
        content:
          application/json:
            schema: {$ref: "#/components/schemas/Snapshot"}
          application/x-protobuf:
            schema: {type: string, format: binary, description: "A fleetrl.v1.Snapshot (proto/fleetrl.proto)."}
      responses:
        "202":
          description: Accepted.
          content:
            application/json:
              schema: {$ref: "#/components/schemas/SnapshotAccepted"}
            application/x-protobuf:
              schema: {type: string, format: binary, description: "A fleetrl.v1.SnapshotAccepted, when Accept asks for it."}
        "400": {$ref: "#/components/responses/Error"}
        "401": {$ref: "#/components/responses/Error"}
        "409": {$ref: "#/components/responses/Error"}
        "413": {$ref: "#/components/responses/Error"}
        "415": {$ref: "#/components/responses/Error"}
        "422": {$ref: "#/components/responses/Error"}
        "500": {$ref: "#/components/responses/Error"}
  /v1/advice:
    post:
      summary: Advice for one snapshot, on demand; nothing is posted or recorded.
      description: |
        V_t is the snapshot's free vehicles, R_t its waiting requests, t its time of day.
      security: [{bearer: []}]
      requestBody:
        required: true
        content:
          application/json:
            schema: {$ref: "#/components/schemas/Snapshot"}
          application/x-protobuf:
            schema: {type: string, format: binary, description: "A fleetrl.v1.Snapshot (proto/fleetrl.proto)."}
      responses:
        "200":
          description: The advice.
          content:
            application/json:
              schema: {$ref: "#/components/schemas/OnDemandAdvice"}
            application/x-protobuf:
              schema: {type: string, format: binary, description: "A fleetrl.v1.OnDemandAdvice, when Accept asks for it."}
        "400": {$ref: "#/components/responses/Error"}
        "401": {$ref: "#/components/responses/Error"}
        "413": {$ref: "#/components/responses/Error"}
        "415": {$ref: "#/components/responses/Error"}
        "422": {$ref: "#/components/responses/Error"}
        "500": {$ref: "#/components/responses/Error"}
  /v1/advice/latest:
    get:
      summary: The latest interval's advice.
      responses:
        "200":
          description: The advice.
          content:
            application/json:
              schema: {$ref: "#/components/schemas/Advice"}
        "404": {$ref: "#/components/responses/Error"}
  /v1/pause:
    post:
      summary: Kill switch on; no advice is issued until resume.
      security: [{bearer: []}]
      responses:
        "200":
          description: Paused.
          content:
            application/json:
              schema: {$ref: "#/components/schemas/Paused"}
        "401": {$ref: "#/components/responses/Error"}
  /v1/resume:
    post:
      summary: Kill switch off.
      security: [{bearer: []}]
      responses:
        "200":
          description: Resumed.
          content:
            application/json:
              schema: {$ref: "#/components/schemas/Paused"}
        "401": {$ref: "#/components/responses/Error"}
  /v1/model:
    get:
      summary: The model being served.
      responses:
        "200":
          description: Its metadata.
          content:
            application/json:
              schema: {$ref: "#/components/schemas/Model"}
  /v1/area:
    get:
      summary: The service area in use (bbox, FLEETRL_BBOX, else the model's training box), its grid, and the cells as GeoJSON polygons.
      responses:
        "200":
          description: The area.
          content:
            application/json:
              schema: {$ref: "#/components/schemas/Area"}
  /v1/model/reload:
    post:
      summary: Load a model (the configured one, a file of the models folder by name, or an uploaded file); a bad one is refused and the old keeps serving.
      security: [{bearer: []}]
      requestBody:
        required: false
        content:
          application/json:
            schema: {$ref: "#/components/schemas/ReloadRequest"}
          application/octet-stream:
            schema: {type: string, format: binary, description: "An ONNX model exported by training/train.py; refusals say why."}
      responses:
        "200":
          description: The new model.
          content:
            application/json:
              schema: {$ref: "#/components/schemas/Model"}
        "400": {$ref: "#/components/responses/Error"}
        "401": {$ref: "#/components/responses/Error"}
        "413": {$ref: "#/components/responses/Error"}
        "422": {$ref: "#/components/responses/Error"}
  /v1/shadow/runs:
    post:
      summary: Replay a day (a bundled scenario's, or the demand recorded from live snapshots) through the service's aggregation and the policy without a recorded forecast (it reads the day's last requests, as before a day is recorded), with and without rebalancing.
      description: |
        One run at a time; poll `GET /v1/shadow/runs/{id}`. Trips and vehicles default to the
        model's training size (see ShadowRunRequest for recorded demand). The policy runs
        whatever `rebalancer` is configured; the run's KPIs are its own (the
        `fleetrl_shadow_kpi` gauges are the live shadow days').
      security: [{bearer: []}]
      requestBody:
        required: true
        content:
          application/json:
            schema: {$ref: "#/components/schemas/ShadowRunRequest"}
      responses:
        "202":
          description: Started.
          content:
            application/json:
              schema: {$ref: "#/components/schemas/ShadowRun"}
        "400": {$ref: "#/components/responses/Error"}
        "401": {$ref: "#/components/responses/Error"}
        "409": {$ref: "#/components/responses/Error"}
        "413": {$ref: "#/components/responses/Error"}
        "415": {$ref: "#/components/responses/Error"}
        "422": {$ref: "#/components/responses/Error"}
  /v1/shadow/runs/{id}:
    get:
      summary: A shadow run (replay jobs `run-N`, live shadow days `live-N`).
      parameters:
        - {name: id, in: path, required: true, schema: {type: string}}
      responses:
        "200":
          description: The run.
          content:
            application/json:
              schema: {$ref: "#/components/schemas/ShadowRun"}
        "404": {$ref: "#/components/responses/Error"}
components:
  securitySchemes:
    bearer:
      type: http
      scheme: bearer
  responses:
    Error:
      description: |
        An error. Codes: malformed_json (400), malformed_protobuf (400), unauthorized (401), not_found (404),
        method_not_allowed (405), no_advice (404), stale_snapshot (409), body_too_large (413),
        snapshot_too_large (413), unsupported_media_type (415), invalid_field (422),
        invalid_time (422), invalid_coordinates (422), duplicate_id (422), model_rejected (422),
        inference_failed (500), timeout (503), draining (503), unknown_scenario (422),
        shadow_busy (409), no_such_run (404), no_recorded_demand (422), audit_log_unwritable (503).
      content:
        application/json:
          schema: {$ref: "#/components/schemas/Error"}
  schemas:
    Error:
      type: object
      required: [error]
      properties:
        error:
          type: object
          required: [code, message]
          properties:
            code: {type: string}
            message: {type: string}
    Status:
      type: object
      required: [status]
      properties:
        status: {type: string}
    Snapshot:
      type: object
      description: "Vehicle ids are unique within a snapshot, and so are request ids: a snapshot that repeats one (JSON Schema cannot say so of a field inside the items) is refused whole with 422 duplicate_id, naming the id."
      required: [time, vehicles]
      properties:
        time: {type: number, minimum: 0, maximum: 253402300799, description: "Unix seconds. With clock = wall, more than 300 s ahead of the service's clock is invalid_time (422)."}
        vehicles:
          type: array
          items: {$ref: "#/components/schemas/Vehicle"}
        requests:
          type: array
          description: Requests waiting for assignment.
          items: {$ref: "#/components/schemas/WaitingRequest"}
    Vehicle:
      type: object
      required: [id, lat, lon, status, capacity]
      properties:
        id: {type: string, minLength: 1, maxLength: 128, description: "Unique within the snapshot."}
        lat: {type: number, minimum: -90, maximum: 90}
        lon: {type: number, minimum: -180, maximum: 180}
        status: {type: string, enum: [free, to_pickup, occupied, rebalancing], description: "Only free vehicles count as available (V_t); the others are told apart for the map and the recorder."}
        capacity: {type: integer, minimum: 1, maximum: 255}
        free_at:
          type: object
          nullable: true
          required: [lat, lon]
          properties:
            lat: {type: number, minimum: -90, maximum: 90}
            lon: {type: number, minimum: -180, maximum: 180}
          description: "A busy vehicle: where it becomes free (its last drop-off, or where it repositions to), when the operator shares it. rebalancer = rl-lookahead runs the day on from the fleet as it is and needs it of every busy vehicle; without it, that decision is the policy's, unchecked. A free vehicle's is ignored. Out-of-range values are invalid_coordinates (422)."
        free_at_time: {type: number, nullable: true, minimum: 0, maximum: 253402300799, description: "When the vehicle becomes free at free_at, Unix seconds (the operator's estimate); without it, the road network's drive from where the vehicle is."}
    WaitingRequest:
      type: object
      required: [id, lat, lon, passengers, requested_at]
      properties:
        id: {type: string, minLength: 1, maxLength: 128, description: "Unique within the snapshot; the same id across snapshots (and days) is the same request."}
        lat: {type: number, minimum: -90, maximum: 90}
        lon: {type: number, minimum: -180, maximum: 180}
        passengers: {type: integer, minimum: 1, maximum: 255}
        requested_at: {type: number, minimum: 0, description: "Unix seconds. A time later than the snapshot's (clocks that disagree) is taken as the snapshot's time and counted in fleetrl_requests_from_the_future_total; the snapshot is not refused."}
        destination:
          type: object
          nullable: true
          description: "Where the rider goes, if the operator shares it. Optional; without it the request is recorded but cannot be replayed (recorded-demand shadow runs skip it as no_destination). Out-of-range values are invalid_coordinates (422)."
          required: [lat, lon]
          properties:
            lat: {type: number, minimum: -90, maximum: 90}
            lon: {type: number, minimum: -180, maximum: 180}
    SnapshotAccepted:
      type: object
      required: [accepted, interval, free_vehicles, interval_requests, outside_area, advice_id]
      properties:
        accepted: {type: boolean}
        interval: {type: integer, description: "Unix time / rebalance interval."}
        free_vehicles: {type: integer}
        interval_requests: {type: integer, description: "Distinct requests seen waiting in this interval so far."}
        outside_area: {type: integer}
        advice_id: {type: string, nullable: true}
    Position:
      type: object
      required: [lat, lon]
      properties:
        lat: {type: number}
        lon: {type: number}
    RebalancingRequest:
      type: object
      required: [id, origin, destination, passengers]
      properties:
        id: {type: string}
        origin: {$ref: "#/components/schemas/Position"}
        destination: {$ref: "#/components/schemas/Position"}
        passengers: {type: integer, enum: [0]}
    Advice:
      type: object
      description: What is POSTed to the dispatcher, with header `Idempotency-Key` = advice_id.
      required: [advice_id, interval, interval_start, expires_at, free_vehicles, counts, requests, model, rebalancer, standing]
      properties:
        advice_id: {type: string}
        interval: {type: integer}
        interval_start: {type: number}
        expires_at: {type: number}
        free_vehicles: {type: integer}
        counts:
          type: array
          description: Rebalancing requests per cell, row-major from the south-west cell.
          items: {type: integer}
        requests:
          type: array
          items: {$ref: "#/components/schemas/RebalancingRequest"}
        model: {type: string, description: "The model_id of the model that gave it: its file name and the first 12 hex digits of its SHA-256 (policy.onnx@3f9a0c1d2e4b); the rebalancer's name when a heuristic gave it."}
        rebalancer: {type: string, enum: [rl, plus-one, t-sar, mcf, none, rl-lookahead], description: "What decided it (the service's rebalancer; under auto, its choice). rl-lookahead: the policy's advice after its check, empty where it was held."}
        standing: {type: boolean, description: "Whether its requests may outnumber the free vehicles and stand through the interval, for the vehicles that free up to take: under divert_rebalancing, or for the policy where the recorded days' trips run one way. False: at most the free vehicles, each served the minute it is issued."}
    OnDemandAdvice:
      allOf:
        - {$ref: "#/components/schemas/Advice"}
        - type: object
          required: [outside_area, paused]
          properties:
            outside_area: {type: integer}
            paused: {type: boolean}
    MapState:
      type: object
      required: [place, shadow, time, interval_s, paused, free_vehicles, requests, forecast, vehicles, waiting, advice, history, history_from, timeline, shadow_days, network, tile_url, points, points_are]
      properties:
        place: {type: string, description: "What the area is called: the shadow scenario (manhattan), else the network file's stem, else empty."}
        shadow: {type: boolean, description: "Shadow mode: the bundled simulator plays the operator."}
        time: {type: number, nullable: true, description: "Unix time of the latest snapshot; null before the first."}
        interval_s: {type: integer}
        paused: {type: boolean}
        free_vehicles: {type: array, items: {type: integer}, description: "Per cell, row-major from the south-west: free vehicles of the latest snapshot (V_t)."}
        requests: {type: array, items: {type: integer}, description: "Per cell: distinct requests seen waiting so far this interval (R_t in the making)."}
        forecast:
          type: array
          nullable: true
          items: {type: number}
          description: "Per cell: the recorded days' forecast of this interval's requests, pooled over the 2 h around it as the policy reads it (before the shrinking toward R_t); null without a recorded day or with forecast = false."
        vehicles:
          type: object
          description: "The latest snapshot's vehicles, flat [lat, lon, lat, lon, ...] to 1e-5 degrees, by status."
          required: [free, occupied]
          properties:
            free: {type: array, items: {type: number}}
            occupied: {type: array, items: {type: number}}
        waiting: {type: array, items: {type: number}, description: "The latest snapshot's waiting requests, flat [lat, lon, ...]."}
        advice:
          nullable: true
          description: The latest interval's advice (without moves when it was issued before the day's history began).
          allOf: [{$ref: "#/components/schemas/MapAdvice"}]
        history:
          type: array
          description: "The latest advice (at most 96; a new shadow day starts afresh) with an interval after `since` (all without it), oldest first."
          items: {$ref: "#/components/schemas/MapAdvice"}
        history_from: {type: integer, nullable: true, description: "The first interval the history keeps; a page drops what it holds from before it."}
        timeline:
          type: array
          description: The latest 48 advice, oldest first, with their fates.
          items:
            type: object
            required: [advice_id, interval, requests, outcome, reason, delivered_late]
            properties:
              advice_id: {type: string}
              interval: {type: integer}
              requests: {type: integer}
              outcome: {type: string, enum: [issued, delivered, delivered_late, dropped, not_posted, served]}
              reason: {type: string, nullable: true}
              delivered_late: {type: boolean}
        shadow_days:
          type: array
          description: Finished live shadow days (at most 30), oldest first.
          items:
            type: object
            required: [id, policy_wait_min, counterfactual_wait_min]
            properties:
              id: {type: string}
              policy_wait_min: {type: number}
              counterfactual_wait_min: {type: number}
        network:
          type: object
          nullable: true
          description: "The road network's size (null without one); its geometry is GET /v1/map/network."
          required: [nodes, links]
          properties:
            nodes: {type: integer}
            links: {type: integer}
        tile_url: {type: string, nullable: true, description: "map_tile_url: a raster tile URL template with {z}, {x}, {y}; null if none."}
        points:
          type: array
          description: "[lat, lon] of the last interval's request origins without a network (at most 2,000, sampled); empty with one."
          items: {type: array, items: {type: number}, minItems: 2, maxItems: 2}
        points_are: {type: string, enum: [network, origins, none], description: "network: the nodes and links are at GET /v1/map/network."}
    MapAdvice:
      type: object
      required: [advice_id, interval, interval_start, counts, requests, free_vehicles, waiting_requests, moves, segments, moved, empty_km]
      properties:
        advice_id: {type: string}
        interval: {type: integer}
        interval_start: {type: number}
        counts: {type: array, items: {type: integer}, description: "Per cell: rebalancing requests (where the advice wants vehicles)."}
        requests: {type: integer, description: "Rebalancing requests in it."}
        free_vehicles: {type: array, items: {type: integer}, description: "Per cell: the V_t it was decided on (empty when not known)."}
        waiting_requests: {type: array, items: {type: integer}, description: "Per cell: the R_t it was decided on (empty when not known)."}
        moves:
          type: array
          description: "Estimated moves: each rebalancing request gets the nearest free vehicle of the snapshot it was decided on (greedy, in order); from == to for a vehicle already in its cell."
          items:
            type: object
            required: [from, to, vehicles, km]
            properties:
              from: {type: integer}
              to: {type: integer}
              vehicles: {type: integer}
              km: {type: number, description: "Their straight-line km together."}
        segments: {type: array, items: {type: number}, description: "Each estimated move, vehicle to request, flat [from_lat, from_lon, to_lat, to_lon, ...] (the first 1,000)."}
        moved: {type: integer, description: "Requests given a vehicle by the estimate (fewer than requests with fewer free vehicles)."}
        empty_km: {type: number, description: "The moves' straight-line km, driven empty."}
    MapNetwork:
      type: object
      required: [nodes, links]
      properties:
        nodes: {type: array, items: {type: number}, description: "Flat [lat, lon, lat, lon, ...] per node, to 1e-5 degrees."}
        links: {type: array, items: {type: integer}, description: "Flat [a, b, a, b, ...]: each link once, undirected, as node indices."}
    Paused:
      type: object
      required: [paused]
      properties:
        paused: {type: boolean}
    ReloadRequest:
      type: object
      additionalProperties: false
      description: "No body (or no file): the configured model again. file: a plain file name in the service's models folder (models_dir). A missing, unreadable and refused file get the same answer."
      properties:
        file: {type: string, nullable: true, minLength: 1}
    Model:
      type: object
      required: [path, layout, nx, ny, bbox_m, bbox_latlon, scenario, trips, vehicles, seed, code_version, model_id, rebalance_interval_min, objective, properties, loaded_at, rebalance_interval_s, rebalancer]
      properties:
        path: {type: string}
        layout: {type: string}
        nx: {type: integer}
        ny: {type: integer}
        bbox_m:
          type: array
          items: {type: number}
        bbox_latlon:
          type: array
          nullable: true
          description: "[min_lat, min_lon, max_lat, max_lon] of the box the model was trained on, WGS84 degrees."
          items: {type: number}
          minItems: 4
          maxItems: 4
        scenario: {type: string}
        trips: {type: string}
        vehicles: {type: string}
        seed: {type: string}
        code_version: {type: string, description: "fleetrl.code_version: the commit of the training code that exported it."}
        model_id: {type: string, description: "What names the model in advice, metrics and logs: its file name and the first 12 hex digits of the SHA-256 of its bytes (policy.onnx@3f9a0c1d2e4b)."}
        rebalance_interval_min:
          type: integer
          nullable: true
          description: "The interval the policy is meant to run at (fleetrl.rebalance_interval_min); null for models that do not record it (they ran at 60)."
        objective:
          type: string
          nullable: true
          description: "The wait it was trained to minimise: pickup or assignment (fleetrl.objective)."
        properties:
          type: object
          additionalProperties: {type: string}
        loaded_at: {type: number}
        rebalance_interval_s: {type: integer, description: "The interval in effect: the config's rebalance_interval_s, else the model's at start (a reload keeps it)."}
        rebalancer: {type: string, enum: [rl, plus-one, t-sar, mcf, none, auto, rl-lookahead], description: "What decides the advice (rebalancer, FLEETRL_REBALANCER); rl is this model, and rl-lookahead this model with each busy decision checked."}
        lookahead:
          type: object
          nullable: true
          description: "With rebalancer = rl-lookahead: its latest interval decision (null before one). Checked where it asks for requests and at least 60 % of the fleet is busy: the day run on 2 h from the snapshot, with its requests and with none, on 8 draws of the latest recorded week (docs/simulator.md); held where none waits riders less by more than a standard error. Unchecked otherwise, with why."
          required: [interval, outcome]
          properties:
            interval: {type: integer}
            outcome: {type: string, enum: [kept, held, nothing_asked, fleet_free, no_network, no_history, no_free_at, failed], description: "kept, held (the advice went out empty), or why it was not checked: nothing_asked, fleet_free (under 60 % busy), no_network, no_history (no recorded day before today), no_free_at (a busy vehicle without free_at), failed (the log says why)."}
        auto:
          type: object
          description: "With rebalancer = auto: what serves now, and the choice made on the latest recorded week (replays of its halves on the road network; docs/simulator.md), or, before a recorded day is over, on today's requests so far (every 3 h from the first)."
          required: [serving, chosen, running, error]
          properties:
            serving: {type: string, enum: [rl, plus-one, t-sar, mcf, none]}
            running: {type: boolean, description: "A choice is being made."}
            error: {type: string, nullable: true, description: "Why the latest choice failed (the one before it stays)."}
            chosen:
              type: object
              nullable: true
              required: [day, days, so_far, trips, vehicles, picked, scores, filled_scores, replays, half_trips, half_vehicles]
              properties:
                day: {type: string, description: "The latest recorded local date replayed (with so_far: today)."}
                days: {type: integer, description: "The recorded days replayed, pooled (the latest week's; with so_far: 1)."}
                so_far: {type: boolean, description: "Chosen on the requests of day so far (no recorded day is over yet), among rl-no-forecast, plus-one and nr (fleetrl eval's auto-today)."}
                trips: {type: integer, description: "Trips of a day: the pooled days' mean (with so_far, the day's so far)."}
                vehicles: {type: integer, description: "The fleet of the interval that started the choice (the halves way scales it to the trips replayed)."}
                picked: {type: string, enum: [rl, rl-no-forecast, plus-one, t-sar, mcf, nr], description: "Eval's name of the choice; nr serves as none, rl-no-forecast as rl."}
                scores:
                  type: array
                  description: "Per candidate, [name, objective minutes per trip] over the replays of the history's halves (docs/simulator.md)."
                  items:
                    type: array
                    items: {oneOf: [{type: string}, {type: number}]}
                    minItems: 2
                    maxItems: 2
                filled_scores:
                  type: array
                  description: "The same over the halves filled up to the day's size."
                  items:
                    type: array
                    items: {oneOf: [{type: string}, {type: number}]}
                    minItems: 2
                    maxItems: 2
                replays: {type: integer}
                half_trips: {type: integer, description: "Trips of a day of the halves way: the smaller of trips and half the history's (0 when the history was too small to replay). Fewer than trips: the halves are thinner days than the one chosen for."}
                half_vehicles: {type: integer, description: "The fleet of a day of the halves way: vehicles scaled to half_trips (0 when the history was too small to replay)."}
    Area:
      type: object
      required: [bbox, nx, ny, model_bbox, transfer, network, cells]
      properties:
        bbox:
          type: array
          description: "[min_lat, min_lon, max_lat, max_lon] of the service area."
          items: {type: number}
          minItems: 4
          maxItems: 4
        nx: {type: integer}
        ny: {type: integer}
        model_bbox:
          type: array
          nullable: true
          description: "[min_lat, min_lon, max_lat, max_lon] of the box the model was trained on (GET /v1/model has the rest)."
          items: {type: number}
          minItems: 4
          maxItems: 4
        transfer: {type: boolean, description: "The model was trained on another box and is applied unchanged."}
        network:
          type: object
          nullable: true
          description: "The operator's road network (config network, FLEETRL_NETWORK) advice points snap to; null: they go to the origins of recent requests in their cell, uniform where there were none."
          required: [path, nodes]
          properties:
            path: {type: string}
            nodes: {type: integer}
        cells:
          type: object
          description: "GeoJSON FeatureCollection: one Polygon (WGS84, [lon, lat]) per cell, properties cell (the index of observations and advice, row-major from the south-west), ix, iy."
          required: [type, features]
          properties:
            type: {type: string, enum: [FeatureCollection]}
            features:
              type: array
              items:
                type: object
                required: [type, properties, geometry]
                properties:
                  type: {type: string, enum: [Feature]}
                  properties:
                    type: object
                    required: [cell, ix, iy]
                    properties:
                      cell: {type: integer}
                      ix: {type: integer}
                      iy: {type: integer}
                  geometry:
                    type: object
                    required: [type, coordinates]
                    properties:
                      type: {type: string, enum: [Polygon]}
                      coordinates:
                        type: array
                        items:
                          type: array
                          items:
                            type: array
                            items: {type: number}
    ShadowRunRequest:
      description: |
        One of two kinds of replay, told apart by `demand`.
        `demand: scenario` (the default) replays `trips` sampled from the bundled scenario's day
        (`scenario`, default: the one shadow mode plays, else the model's training scenario; an
        empty body `{}` replays that). `demand: recorded` replays one local day (`day`, default: the
        latest) of the waiting requests the service recorded from ingested snapshots, on the
        network of `scenario` (default: the model's training scenario), with `vehicles`
        (default: the largest fleet a snapshot of that day reported); it takes no `trips`, and
        scenario demand takes no `day`. A field given as null is as if absent (its default).
        Errors: invalid_field (422: a field the kind does not take, a bad `day`),
        unknown_scenario (422: also a default that is not a bundled scenario on a map),
        no_recorded_demand (422: nothing recorded on that day), shadow_busy (409).
      oneOf:
        - {$ref: "#/components/schemas/ScenarioShadowRunRequest"}
        - {$ref: "#/components/schemas/RecordedShadowRunRequest"}
    ScenarioShadowRunRequest:
      type: object
      additionalProperties: false
      properties:
        demand: {type: string, enum: [scenario], default: scenario}
        scenario: {nullable: true, allOf: [{$ref: "#/components/schemas/ShadowScenario"}]}
        trips: {type: integer, nullable: true, minimum: 1, maximum: 1000000}
        vehicles: {type: integer, nullable: true, minimum: 1, maximum: 100000}
        seed: {type: integer, nullable: true, minimum: 0}
        day: {type: string, nullable: true, enum: [null], description: "Null only (as if absent): scenario demand takes no day."}
    RecordedShadowRunRequest:
      type: object
      additionalProperties: false
      required: [demand]
      properties:
        demand: {type: string, enum: [recorded]}
        scenario: {nullable: true, allOf: [{$ref: "#/components/schemas/ShadowScenario"}]}
        day: {type: string, nullable: true, format: date, description: "The local day (utc_offset_min), YYYY-MM-DD; null or absent: the latest."}
        vehicles: {type: integer, nullable: true, minimum: 1, maximum: 100000}
        seed: {type: integer, nullable: true, minimum: 0}
        trips: {type: integer, nullable: true, enum: [null], description: "Null only (as if absent): recorded demand replays the day's own requests."}
    ShadowScenario:
      type: string
      enum: [chicago-loop, chicago-loop-saturday, chicago-loop-tuesday, manhattan]
      description: "The synthetic city has no map (WGS84) and cannot be replayed here."
    ShadowSpec:
      type: object
      required: [scenario, demand, trips, vehicles, seed]
      properties:
        scenario: {type: string}
        demand: {type: string, enum: [scenario, recorded]}
        trips: {type: integer, description: "With recorded demand, the day's recorded requests."}
        vehicles: {type: integer}
        seed: {type: integer}
        day: {type: string, format: date, description: "Recorded demand only."}
        objective: {type: string, enum: [pickup, assignment], description: "The wait the KPIs lead with (the service's objective)."}
    RecordedDay:
      type: object
      description: What a recorded-demand replay made of the day's requests.
      required: [day, requests, replayed, skipped, fleet, evicted, in_progress]
      properties:
        day: {type: string, format: date}
        requests: {type: integer, description: "Requests recorded on that day."}
        replayed: {type: integer, description: "Of them, replayed as trips."}
        skipped:
          type: object
          description: "The others, by reason: no_destination, outside_area (an end outside the network's grid), too_many_passengers (more than the simulated vehicles' 4 seats)."
          additionalProperties: {type: integer}
        fleet: {type: integer, description: "The largest fleet a snapshot of that day reported."}
        evicted: {type: integer, description: "Requests of that day dropped to stay within record_capacity before the replay: the replay lacks them."}
        in_progress: {type: boolean, description: "No snapshot after the day's end was seen: the replay has only its start."}
    ShadowRun:
      type: object
      required: [id, status, spec, started_at, finished_at, report, error]
      properties:
        id: {type: string}
        status: {type: string, enum: [running, done, failed]}
        spec: {$ref: "#/components/schemas/ShadowSpec"}
        started_at: {type: number}
        finished_at: {type: number, nullable: true}
        report:
          nullable: true
          allOf: [{$ref: "#/components/schemas/ShadowReport"}]
        error: {type: string, nullable: true}
        recorded:
          description: Recorded demand only, once the run has finished.
          allOf: [{$ref: "#/components/schemas/RecordedDay"}]
    ShadowReport:
      type: object
      required: [policy, counterfactual, snapshots, advice, observation_mismatches, wall_s]
      properties:
        policy: {$ref: "#/components/schemas/Kpis"}
        counterfactual: {$ref: "#/components/schemas/Kpis"}
        snapshots: {type: integer}
        advice: {type: integer}
        observation_mismatches: {type: integer, description: "Intervals where the service's observation differed from the simulator's own (0 expected)."}
        wall_s: {type: number}
    Kpis:
      type: object
      required: [requests, served, objective, wait_min, mean_wait_min, pickup_wait_min, p95_wait_min, failed_rate, empty_km_share, rebalancing_issued]
      properties:
        requests: {type: integer}
        served: {type: integer}
        objective: {type: string, enum: [pickup, assignment]}
        wait_min: {type: number, description: "Mean wait of the objective, minutes."}
        mean_wait_min: {type: number, description: "Mean wait for assignment (the paper's), minutes."}
        pickup_wait_min: {type: number, description: "Mean wait until pick-up (failed requests until they failed), minutes."}
        p95_wait_min: {type: number, description: "p95 of the objective's wait, minutes."}
        failed_rate: {type: number}
        empty_km_share: {type: number}
        rebalancing_issued: {type: integer}
