openapi: 3.1.0
info:
  title: portalfarm
  description: A distributed tile render farm for scenes with viewing portals. Clients submit jobs and fetch images (tag `jobs`); workers lease work units, render them and send binary results (tag `worker`). Errors are JSON `{error, detail, line?}`. The web dashboard is served at `/` (not part of this document).
  license:
    name: MIT OR Apache-2.0
    identifier: MIT OR Apache-2.0
  version: '1'
paths:
  /healthz:
    get:
      tags:
      - health
      summary: Liveness.
      operationId: healthz
      responses:
        '200':
          description: The process is up
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/Health'
  /metrics:
    get:
      tags:
      - health
      summary: |-
        Prometheus metrics (text format 0.0.4). Protected by the client
        (operator) token.
      operationId: metrics
      responses:
        '200':
          description: Prometheus text exposition
          content:
            text/plain:
              schema:
                type: string
        '400':
          $ref: '#/components/responses/BadQuery'
        '401':
          $ref: '#/components/responses/Unauthorized'
        '403':
          $ref: '#/components/responses/Foreign'
      security:
      - client_token: []
  /readyz:
    get:
      tags:
      - health
      summary: 'Readiness: the database is usable.'
      operationId: readyz
      responses:
        '200':
          description: Ready
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/Health'
        '503':
          description: The database is not usable
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/ErrorBody'
  /v1/jobs:
    get:
      tags:
      - jobs
      summary: List jobs, newest first.
      operationId: list_jobs
      parameters:
      - name: limit
        in: query
        description: Page size, 1..=500, default 50
        required: false
        schema:
          type: integer
          format: int32
          maximum: 500
          minimum: 1
      - name: before
        in: query
        description: The `next` cursor of the previous page
        required: false
        schema:
          type: string
      - name: state
        in: query
        description: Only jobs in this state
        required: false
        schema:
          $ref: '#/components/schemas/JobState'
      responses:
        '200':
          description: ''
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/JobList'
        '400':
          description: Bad query
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/ErrorBody'
        '401':
          $ref: '#/components/responses/Unauthorized'
        '403':
          $ref: '#/components/responses/Foreign'
      security:
      - client_token: []
    post:
      tags:
      - jobs
      summary: Submit a job.
      description: |-
        The scene text is parsed and validated, the settings resolved against
        the scene's defaults and the server's limits. With an `Idempotency-Key`
        header a retried identical request returns the job it created (200).
      operationId: create_job
      parameters:
      - name: Idempotency-Key
        in: header
        description: 'Makes retries safe: 1 to 200 visible ASCII characters (no spaces), given once'
        required: false
        schema:
          type:
          - string
          - 'null'
      requestBody:
        content:
          application/json:
            schema:
              $ref: '#/components/schemas/SubmitJob'
        required: true
      responses:
        '200':
          description: 'Same Idempotency-Key and body as an earlier request: that job'
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/Job'
        '201':
          description: Accepted
          headers:
            Location:
              schema:
                type: string
              description: The job's URL
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/Job'
        '400':
          description: Malformed body
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/ErrorBody'
        '401':
          $ref: '#/components/responses/Unauthorized'
        '403':
          $ref: '#/components/responses/Foreign'
        '408':
          $ref: '#/components/responses/SlowBody'
        '409':
          description: Idempotency-Key reused with a different body, or naming a stored job that could not be restored
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/ErrorBody'
        '413':
          description: Scene or body too large (a scene's canonical JSON larger than `--max-open-scene-bytes` too)
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/ErrorBody'
        '415':
          description: Not JSON
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/ErrorBody'
        '422':
          description: Invalid scene (with line) or settings
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/ErrorBody'
        '503':
          description: '`queue_full`: the unfinished jobs hold as many work units as `--max-open-units` allows, are as many as `--max-open-jobs` allows, or hold as many bytes of scenes as `--max-open-scene-bytes` allows (the detail says which and how many), `unavailable`: its store could not record the job, or `busy`: a body without Content-Length grew past 1 MiB while other submissions held the memory it needed. Retry after `Retry-After` seconds (with the same Idempotency-Key, the job is not made twice)'
          headers:
            Retry-After:
              schema:
                type: integer
                format: int32
                minimum: 0
              description: Seconds to wait before a retry
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/ErrorBody'
      security:
      - client_token: []
  /v1/jobs/{id}:
    get:
      tags:
      - jobs
      summary: A job's state and progress.
      operationId: get_job
      parameters:
      - name: id
        in: path
        description: Job id
        required: true
        schema:
          type: string
      responses:
        '200':
          description: ''
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/Job'
        '400':
          $ref: '#/components/responses/BadQueryOrId'
        '401':
          $ref: '#/components/responses/Unauthorized'
        '403':
          $ref: '#/components/responses/Foreign'
        '404':
          description: No such job, or one forgotten after `--keep-finished-secs`
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/ErrorBody'
      security:
      - client_token: []
    delete:
      tags:
      - jobs
      summary: Cancel a job (idempotent; a finished job is returned unchanged).
      operationId: cancel_job
      parameters:
      - name: id
        in: path
        description: Job id
        required: true
        schema:
          type: string
      responses:
        '200':
          description: The job, now canceled (or already ended)
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/Job'
        '400':
          $ref: '#/components/responses/BadQueryOrId'
        '401':
          $ref: '#/components/responses/Unauthorized'
        '403':
          $ref: '#/components/responses/Foreign'
        '404':
          description: ''
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/ErrorBody'
        '503':
          description: Its store could not record the end; the job is canceled in memory; retry
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/ErrorBody'
      security:
      - client_token: []
  /v1/jobs/{id}/events:
    get:
      tags:
      - jobs
      summary: |-
        Server-sent events of one job: `state` (first, and on every change),
        `progress`, and `unit` (with its rectangle). Ends after a terminal state,
        and after the server's longest stream life (default 10 minutes): a
        client that still wants events reconnects and starts from a fresh
        `state`, so nothing is lost.
      operationId: job_events
      parameters:
      - name: id
        in: path
        description: Job id
        required: true
        schema:
          type: string
      responses:
        '200':
          description: A stream of events; each `data` is one JobEvent in JSON, and the event name is its `type`
          content:
            text/event-stream:
              schema:
                type: object
                description: One server-sent event. Comment lines (keep-alives) carry no event.
                required:
                - event
                - data
                properties:
                  data:
                    type: string
                    description: 'The event as JSON: a `JobEvent` whose `type` is the event name'
                    contentSchema:
                      $ref: '#/components/schemas/JobEvent'
                    contentMediaType: application/json
                  event:
                    type: string
                    enum:
                    - state
                    - progress
                    - unit
        '400':
          $ref: '#/components/responses/BadQueryOrId'
        '401':
          $ref: '#/components/responses/Unauthorized'
        '403':
          $ref: '#/components/responses/Foreign'
        '404':
          description: ''
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/ErrorBody'
      security:
      - client_token: []
  /v1/jobs/{id}/image:
    get:
      tags:
      - jobs
      summary: |-
        The job's image. While it runs: finished units in place, the rest
        transparent (alpha 0). With `x0`, `y0`, `x1`, `y1` (all four): only that
        rectangle (half-open, inside the frame), e.g. the `rect` of a `unit`
        event, so a live view fetches what changed instead of the whole image.
      operationId: get_image
      parameters:
      - name: id
        in: path
        description: Job id
        required: true
        schema:
          type: string
      - name: format
        in: query
        description: png (default, RGBA 8-bit sRGB), pfm (linear float RGB) or exr (linear float RGBA)
        required: false
        schema:
          type: string
      - name: x0
        in: query
        description: Left edge of a rectangle (inclusive)
        required: false
        schema:
          type: integer
          format: int32
          minimum: 0
      - name: y0
        in: query
        description: Top edge of a rectangle (inclusive)
        required: false
        schema:
          type: integer
          format: int32
          minimum: 0
      - name: x1
        in: query
        description: Right edge of a rectangle (exclusive)
        required: false
        schema:
          type: integer
          format: int32
          minimum: 0
      - name: y1
        in: query
        description: Bottom edge of a rectangle (exclusive)
        required: false
        schema:
          type: integer
          format: int32
          minimum: 0
      responses:
        '200':
          description: The image
          content:
            image/png:
              schema:
                type: array
                items:
                  type: integer
                  format: int32
                  minimum: 0
            image/x-portable-floatmap:
              schema:
                type: array
                items:
                  type: integer
                  format: int32
                  minimum: 0
            image/x-exr:
              schema:
                type: array
                items:
                  type: integer
                  format: int32
                  minimum: 0
        '400':
          description: ''
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/ErrorBody'
        '401':
          $ref: '#/components/responses/Unauthorized'
        '403':
          $ref: '#/components/responses/Foreign'
        '404':
          description: ''
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/ErrorBody'
        '503':
          description: Its store could not give the stored image; retry
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/ErrorBody'
      security:
      - client_token: []
  /v1/openapi.yaml:
    get:
      tags:
      - health
      summary: This API's OpenAPI document.
      operationId: openapi_yaml
      responses:
        '200':
          description: OpenAPI 3.1 document (a YAML mapping)
          content:
            application/yaml:
              schema:
                type: object
        '400':
          $ref: '#/components/responses/BadQuery'
  /v1/scenes:
    get:
      tags:
      - jobs
      summary: The scenes bundled with the server (`scenes/*.obj`), by name.
      operationId: list_scenes
      responses:
        '200':
          description: ''
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/SceneList'
        '400':
          $ref: '#/components/responses/BadQuery'
        '401':
          $ref: '#/components/responses/Unauthorized'
        '403':
          $ref: '#/components/responses/Foreign'
      security:
      - client_token: []
  /v1/worker/lease:
    post:
      tags:
      - worker
      summary: |-
        Lease one work unit. Long-polls up to the server's wait; 204 if no work
        came up in that time.
      operationId: lease
      requestBody:
        content:
          application/json:
            schema:
              $ref: '#/components/schemas/LeaseRequest'
        required: true
      responses:
        '200':
          description: A unit to render
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/Lease'
        '204':
          description: No work right now; ask again
        '400':
          description: ''
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/ErrorBody'
        '401':
          $ref: '#/components/responses/Unauthorized'
        '403':
          $ref: '#/components/responses/Foreign'
        '404':
          description: 'Unknown worker id (`unknown_worker`): register again'
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/ErrorBody'
        '408':
          $ref: '#/components/responses/SlowBody'
        '413':
          $ref: '#/components/responses/TooLarge'
        '415':
          $ref: '#/components/responses/UnsupportedMedia'
      security:
      - worker_token: []
  /v1/worker/leases:
    post:
      tags:
      - worker
      summary: |-
        Lease up to `max` work units in one request, each with its own lease
        (fencing token and deadline). Long-polls for the first up to the
        server's wait, or the request's `wait_ms` if shorter; 204 if no work
        came up in that time.
      operationId: lease_batch
      requestBody:
        content:
          application/json:
            schema:
              $ref: '#/components/schemas/LeaseBatchRequest'
        required: true
      responses:
        '200':
          description: 1..=max units to render
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/LeaseBatch'
        '204':
          description: No work right now; ask again
        '400':
          description: Malformed body, or max outside 1..=256
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/ErrorBody'
        '401':
          $ref: '#/components/responses/Unauthorized'
        '403':
          $ref: '#/components/responses/Foreign'
        '404':
          description: 'Unknown worker id (`unknown_worker`): register again'
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/ErrorBody'
        '408':
          $ref: '#/components/responses/SlowBody'
        '413':
          $ref: '#/components/responses/TooLarge'
        '415':
          $ref: '#/components/responses/UnsupportedMedia'
      security:
      - worker_token: []
  /v1/worker/leases/{id}:
    delete:
      tags:
      - worker
      summary: |-
        Give a lease back (the worker is stopping, or cannot start the unit);
        its unit is requeued at once. With `stopping=true` the lease's worker
        is stopping: it is granted nothing more, and a long poll of its is
        answered 204 at once (else, woken by the requeue, that poll would be
        granted the unit back).
      operationId: release
      parameters:
      - name: id
        in: path
        description: Lease id
        required: true
        schema:
          type: string
      - name: stopping
        in: query
        description: 'The worker is stopping: grant it nothing more (default false)'
        required: false
        schema:
          type: boolean
      responses:
        '204':
          description: Released (or had already ended)
        '400':
          description: Unknown or repeated query parameter, stopping not true or false, or a malformed id
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/ErrorBody'
        '401':
          $ref: '#/components/responses/Unauthorized'
        '403':
          $ref: '#/components/responses/Foreign'
        '404':
          description: Not a lease of this farm
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/ErrorBody'
      security:
      - worker_token: []
  /v1/worker/leases/{id}/failure:
    post:
      tags:
      - worker
      summary: |-
        Report that a unit failed to render; it returns to the queue. Repeated
        failures keep the worker off the job, and fail the job.
      operationId: report_failure
      parameters:
      - name: id
        in: path
        description: Lease id
        required: true
        schema:
          type: string
      requestBody:
        content:
          application/json:
            schema:
              $ref: '#/components/schemas/FailureReport'
        required: true
      responses:
        '204':
          description: Recorded (a lease that already ended changes nothing)
        '400':
          $ref: '#/components/responses/BadQueryOrId'
        '401':
          $ref: '#/components/responses/Unauthorized'
        '403':
          $ref: '#/components/responses/Foreign'
        '404':
          description: Not a lease of this farm
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/ErrorBody'
        '408':
          $ref: '#/components/responses/SlowBody'
        '413':
          $ref: '#/components/responses/TooLarge'
        '415':
          $ref: '#/components/responses/UnsupportedMedia'
        '503':
          description: Its store could not record the job's end; the failure is counted; retry
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/ErrorBody'
      security:
      - worker_token: []
  /v1/worker/leases/{id}/heartbeat:
    post:
      tags:
      - worker
      summary: |-
        Extend a lease. `cancel` says the lease is no longer the worker's alone;
        its `reason` says whether to drop the unit or keep a finished result.
      operationId: heartbeat
      parameters:
      - name: id
        in: path
        description: Lease id
        required: true
        schema:
          type: string
      - name: worker_id
        in: query
        description: 'The sender: named the renderer of a lease from before a coordinator restart, which this heartbeat takes back'
        required: false
        schema:
          type: string
      responses:
        '200':
          description: ''
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/HeartbeatReply'
        '400':
          description: Unknown or repeated query parameter, or bad worker_id
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/ErrorBody'
        '401':
          $ref: '#/components/responses/Unauthorized'
        '403':
          $ref: '#/components/responses/Foreign'
        '404':
          description: Not a lease of this farm
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/ErrorBody'
      security:
      - worker_token: []
  /v1/worker/leases/{id}/result:
    put:
      tags:
      - worker
      summary: |-
        Submit a unit's result: the binary `TileBuffer` encoding (little-endian:
        magic `PFT4`, rect, ray count, the length of the non-finite list, the
        count of all non-finite samples and the count of clipped samples, per
        pixel the sample count and the fixed-point sums in their shortest form,
        then the first 16 non-finite samples; `PFT1` to `PFT3` are still read, see
        `render::film::TileEncoding`).
        Answered only once the result is durable.
      operationId: submit_result
      parameters:
      - name: id
        in: path
        description: Lease id
        required: true
        schema:
          type: string
      - name: worker_id
        in: query
        description: 'The sender: credited with the unit when its lease is from before a coordinator restart'
        required: false
        schema:
          type: string
      requestBody:
        description: TileBuffer::encode bytes
        content:
          application/octet-stream:
            schema:
              type: array
              items:
                type: integer
                format: int32
                minimum: 0
        required: true
      responses:
        '200':
          description: ''
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/ResultReply'
        '400':
          description: Unknown or repeated query parameter, or bad worker_id
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/ErrorBody'
        '401':
          $ref: '#/components/responses/Unauthorized'
        '403':
          $ref: '#/components/responses/Foreign'
        '404':
          description: Not a lease of this farm
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/ErrorBody'
        '408':
          $ref: '#/components/responses/SlowBody'
        '413':
          description: Body larger than the unit allows
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/ErrorBody'
        '415':
          description: Not application/octet-stream
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/ErrorBody'
        '422':
          description: Wrong rectangle, size or sample counts
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/ErrorBody'
        '503':
          description: 'Not durable yet; or `busy`: a body without Content-Length grew past 1 MiB while other uploads held the memory it needed; retry'
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/ErrorBody'
      security:
      - worker_token: []
  /v1/worker/register:
    post:
      tags:
      - worker
      summary: Register a worker; the answer fixes the lease timings it must follow.
      operationId: register
      requestBody:
        content:
          application/json:
            schema:
              $ref: '#/components/schemas/RegisterWorker'
        required: true
      responses:
        '200':
          description: ''
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/Registered'
        '400':
          description: Malformed body, a bad name, or slots outside 1..=4096
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/ErrorBody'
        '401':
          $ref: '#/components/responses/Unauthorized'
        '403':
          $ref: '#/components/responses/Foreign'
        '408':
          $ref: '#/components/responses/SlowBody'
        '409':
          description: The worker's renderer differs from the coordinator's
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/ErrorBody'
        '413':
          $ref: '#/components/responses/TooLarge'
        '415':
          $ref: '#/components/responses/UnsupportedMedia'
      security:
      - worker_token: []
  /v1/worker/results:
    post:
      tags:
      - worker
      summary: |-
        Submit finished results in one request, each for its own lease, and
        lease the next units in the same round trip (`?lease=N`, never waiting).
        Every item is judged on its own, exactly as `PUT
        /v1/worker/leases/{id}/result` would judge it; the accepted ones are
        made durable in one transaction before the answer.
      operationId: submit_results
      parameters:
      - name: worker_id
        in: query
        description: The worker; required with `lease`
        required: false
        schema:
          type: string
      - name: lease
        in: query
        description: Also lease up to this many units, 0..=256 (default 0)
        required: false
        schema:
          type: integer
          format: int32
          minimum: 0
      requestBody:
        description: 'Little-endian: magic `PFB1`, u32 count (1..=256), then per result a u16 lease-id length, the id, a u32 length and the `TileBuffer::encode` bytes'
        content:
          application/octet-stream:
            schema:
              type: array
              items:
                type: integer
                format: int32
                minimum: 0
        required: true
      responses:
        '200':
          description: One status per result, in order, and the new leases
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/ResultBatchReply'
        '400':
          description: Malformed batch framing or query, or more than 256 items or leases
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/ErrorBody'
        '401':
          $ref: '#/components/responses/Unauthorized'
        '403':
          $ref: '#/components/responses/Foreign'
        '408':
          $ref: '#/components/responses/SlowBody'
        '413':
          description: Body larger than 64 MiB
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/ErrorBody'
        '415':
          description: Not application/octet-stream
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/ErrorBody'
        '503':
          description: 'Not durable yet; nothing was applied; or `busy`: a body without Content-Length grew past 1 MiB while other uploads held the memory it needed; retry'
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/ErrorBody'
      security:
      - worker_token: []
  /v1/worker/scenes/{hash}:
    get:
      tags:
      - worker
      summary: A scene's canonical JSON description, by content hash.
      operationId: get_scene
      parameters:
      - name: hash
        in: path
        description: blake3 hex of the scene's canonical JSON
        required: true
        schema:
          type: string
      responses:
        '200':
          description: The scene description (JSON); its blake3 is the hash
          content:
            application/json:
              schema:
                type: object
        '400':
          $ref: '#/components/responses/BadQueryOrId'
        '401':
          $ref: '#/components/responses/Unauthorized'
        '403':
          $ref: '#/components/responses/Foreign'
        '404':
          description: ''
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/ErrorBody'
        '503':
          description: Its store could not give the scene; retry
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/ErrorBody'
      security:
      - worker_token: []
  /v1/worker/workers/{id}:
    delete:
      tags:
      - worker
      summary: |-
        A worker says it stopped, after giving back the leases it knows of: it
        is listed offline, its id is retired, and any lease still under it (a
        grant its dropped long poll never delivered) is requeued.
      operationId: leave
      parameters:
      - name: id
        in: path
        description: Worker id, from the registration
        required: true
        schema:
          type: string
      responses:
        '204':
          description: Listed offline
        '400':
          $ref: '#/components/responses/BadQueryOrId'
        '401':
          $ref: '#/components/responses/Unauthorized'
        '403':
          $ref: '#/components/responses/Foreign'
        '404':
          description: Not a worker this coordinator knows
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/ErrorBody'
        '503':
          description: Its store could not record the leave (it is retired in memory already); retry
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/ErrorBody'
      security:
      - worker_token: []
  /v1/workers:
    get:
      tags:
      - jobs
      summary: 'The workers seen in the last hour (since the coordinator started): state, current units, throughput.'
      operationId: list_workers
      responses:
        '200':
          description: ''
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/WorkerList'
        '400':
          $ref: '#/components/responses/BadQuery'
        '401':
          $ref: '#/components/responses/Unauthorized'
        '403':
          $ref: '#/components/responses/Foreign'
      security:
      - client_token: []
components:
  schemas:
    BatchItemReply:
      type: object
      required:
      - lease_id
      - status
      properties:
        error:
          type:
          - string
          - 'null'
          description: Why the item was rejected.
        lease_id:
          type: string
        status:
          $ref: '#/components/schemas/BatchItemStatus'
    BatchItemStatus:
      type: string
      description: What became of one result of a batch.
      enum:
      - accepted
      - duplicate
      - discarded
      - unknown_lease
      - rejected
    BundledScene:
      type: object
      description: One bundled scene (`scenes/*.obj`, embedded in the binary).
      required:
      - name
      - description
      - text
      properties:
        description:
          type: string
          description: The file's first comment line.
        name:
          type: string
          description: File name without `.obj`, e.g. `hallway`.
        text:
          type: string
          description: The scene text, ready to submit as `SubmitJob.scene`.
    CurrentUnit:
      type: object
      description: A unit a worker holds a live lease on.
      required:
      - job_id
      - unit
      - rect
      - samples
      properties:
        job_id:
          type: string
        rect:
          $ref: '#/components/schemas/Rect'
        samples:
          $ref: '#/components/schemas/SampleRange'
        unit:
          type: integer
          format: int32
          minimum: 0
    ErrorBody:
      type: object
      description: Body of every error answer.
      required:
      - error
      - detail
      properties:
        detail:
          type: string
          description: What was wrong, for people.
        error:
          type: string
          description: A stable machine-readable code, e.g. `invalid_scene`.
        line:
          type:
          - integer
          - 'null'
          format: int32
          description: Line of the scene text at fault, for scene errors.
          minimum: 0
    FailureReport:
      type: object
      required:
      - error
      properties:
        error:
          type: string
          description: What went wrong while rendering the unit.
      additionalProperties: false
    Health:
      type: object
      required:
      - status
      properties:
        status:
          type: string
    HeartbeatReply:
      type: object
      required:
      - deadline_ms
      - cancel
      properties:
        cancel:
          type: boolean
          description: |-
            The lease is no longer this worker's alone. `reason` says why: the
            job was canceled or finished, or the unit was completed by someone
            else (stop working on it); or the unit was re-leased to another
            worker, or this worker ended the lease (reasons `unit re-leased`,
            `lease ended by its worker`), when the unit is still open and a
            result on this lease is still taken: keep a finished one.
        deadline_ms:
          type: integer
          format: int64
          description: New deadline, milliseconds since the Unix epoch.
          minimum: 0
        lease_ms:
          type:
          - integer
          - 'null'
          format: int64
          description: |-
            The lease's duration from now on; heartbeat well within it. It
            differs from the grant's `lease_ms` when the coordinator restarted
            with another `--lease-ms` since.
          minimum: 0
        reason:
          type:
          - string
          - 'null'
          description: Why `cancel` is set.
    IntegratorKind:
      type: string
      description: Which transport algorithm traces each sample.
      enum:
      - whitted
      - path
      - reference
    Job:
      type: object
      required:
      - id
      - name
      - state
      - priority
      - scene_hash
      - settings
      - progress
      - timings
      - non_finite_count
      - non_finite
      properties:
        clipped_count:
          type: integer
          format: int64
          description: |-
            How many samples had a channel past radiance 2^31 (the film's
            fixed-point range): each was added at that bound, so the image is
            darker there than the scene says.
          minimum: 0
        error:
          type:
          - string
          - 'null'
          description: Why the job failed.
        id:
          type: string
        name:
          type: string
        non_finite:
          type: array
          items:
            $ref: '#/components/schemas/NonFiniteSample'
        non_finite_count:
          type: integer
          format: int64
          description: |-
            How many non-finite samples were seen, and the first 16 of them in
            frame order (row, column, sample index).
          minimum: 0
        other_workers:
          oneOf:
          - type: 'null'
          - $ref: '#/components/schemas/OtherWorkers'
            description: |-
              The workers left out of `workers`, and the units they rendered;
              null when none is.
        priority:
          type: integer
          format: int32
        progress:
          $ref: '#/components/schemas/Progress'
        scene_hash:
          type: string
          description: blake3 of the parsed scene's canonical JSON.
        settings:
          $ref: '#/components/schemas/RenderSettings'
          description: The resolved settings the job renders with.
        state:
          $ref: '#/components/schemas/JobState'
        timings:
          $ref: '#/components/schemas/Timings'
        workers:
          type: array
          items:
            $ref: '#/components/schemas/JobWorker'
          description: |-
            Workers whose results were merged into the image, with their unit
            counts (stored with the units, so kept across restarts), by id: the
            32 that rendered the most units, when more did (`JOB_WORKERS_SHOWN`).
    JobEvent:
      oneOf:
      - type: object
        description: The whole job, sent first and on every state change.
        required:
        - job
        - type
        properties:
          job:
            $ref: '#/components/schemas/Job'
          type:
            type: string
            enum:
            - state
      - type: object
        required:
        - job_id
        - progress
        - type
        properties:
          job_id:
            type: string
          progress:
            $ref: '#/components/schemas/Progress'
          type:
            type: string
            enum:
            - progress
      - type: object
        description: A unit's result was merged into the image.
        required:
        - job_id
        - unit
        - rect
        - samples
        - type
        properties:
          job_id:
            type: string
          rect:
            $ref: '#/components/schemas/Rect'
          samples:
            $ref: '#/components/schemas/SampleRange'
          type:
            type: string
            enum:
            - unit
          unit:
            type: integer
            format: int32
            minimum: 0
      description: |-
        One server-sent event of `GET /v1/jobs/{id}/events`; the SSE event name
        is the `type` tag (`state`, `progress`, `unit`).
    JobList:
      type: object
      description: '`GET /v1/jobs` answer, newest first.'
      required:
      - jobs
      properties:
        jobs:
          type: array
          items:
            $ref: '#/components/schemas/Job'
        next:
          type:
          - string
          - 'null'
          description: Pass as `before` to get the next (older) page; null on the last page.
    JobState:
      type: string
      enum:
      - queued
      - running
      - completed
      - failed
      - canceled
    JobWorker:
      type: object
      description: A worker's share of a job.
      required:
      - worker_id
      - name
      - units
      properties:
        name:
          type: string
        units:
          type: integer
          format: int64
          minimum: 0
        worker_id:
          type: string
    Lease:
      type: object
      description: 'One work unit leased to a worker: a tile times a range of samples.'
      required:
      - lease_id
      - job_id
      - scene_hash
      - settings
      - unit
      - rect
      - samples
      - deadline_ms
      - lease_ms
      properties:
        deadline_ms:
          type: integer
          format: int64
          description: |-
            Milliseconds since the Unix epoch after which the unit returns to
            the queue unless heartbeated.
          minimum: 0
        job_id:
          type: string
        lease_id:
          type: string
          description: 'Fencing token: every later call about this unit names it.'
        lease_ms:
          type: integer
          format: int64
          description: The lease's duration; heartbeat well within it.
          minimum: 0
        rect:
          $ref: '#/components/schemas/Rect'
        samples:
          $ref: '#/components/schemas/SampleRange'
        scene_hash:
          type: string
          description: Fetch the scene with `GET /v1/worker/scenes/{scene_hash}`.
        settings:
          $ref: '#/components/schemas/RenderSettings'
        unit:
          type: integer
          format: int32
          minimum: 0
    LeaseBatch:
      type: object
      description: Units leased in one request, each with its own lease.
      required:
      - leases
      properties:
        leases:
          type: array
          items:
            $ref: '#/components/schemas/Lease'
    LeaseBatchRequest:
      type: object
      description: '`POST /v1/worker/leases` body.'
      required:
      - worker_id
      properties:
        max:
          type: integer
          format: int32
          description: Most units to lease, `1..=256` (the worker's free slots).
          maximum: 256
          minimum: 1
        wait_ms:
          type:
          - integer
          - 'null'
          format: int64
          description: |-
            How long the worker waits for the answer, in milliseconds: the poll
            is held at most this long (and at most the coordinator's
            `--poll-wait-ms`). Without it, the coordinator's wait. A worker
            keeps its registration (and the wait it was told) across a
            coordinator restart with a longer wait, and timed its polls out
            first: a unit granted at that moment waited out a lease.
          minimum: 0
        worker_id:
          type: string
      additionalProperties: false
    LeaseRequest:
      type: object
      required:
      - worker_id
      properties:
        worker_id:
          type: string
      additionalProperties: false
    NonFiniteSample:
      type: object
      description: A sample whose radiance was NaN or infinite (it contributed zero).
      required:
      - x
      - y
      - sample
      properties:
        sample:
          type: integer
          format: int32
          minimum: 0
        x:
          type: integer
          format: int32
          minimum: 0
        y:
          type: integer
          format: int32
          minimum: 0
    OtherWorkers:
      type: object
      description: The workers of a job past the 32 its answer names (`JOB_WORKERS_SHOWN`).
      required:
      - workers
      - units
      properties:
        units:
          type: integer
          format: int64
          minimum: 0
        workers:
          type: integer
          format: int64
          minimum: 0
    PortalLight:
      type: string
      description: |-
        How light from emitters reaches a shading point through portals
        (DESIGN.md section 2).
      enum:
      - none
      - naive
      - center
      - stochastic
      - image
      - mis
    Progress:
      type: object
      description: How far a job has come. "Samples" count pixel samples (pixels x spp).
      required:
      - units_done
      - units_total
      - samples_done
      - samples_total
      - fraction
      properties:
        eta_seconds:
          type:
          - number
          - 'null'
          format: double
          description: |-
            Estimated seconds until completion at the rate of the last 15 s or so
            (so added or lost workers show within that time); absent until
            there is a rate to go by, while no unit has finished for twice the
            time one takes at that rate plus a second (waiting for a lost
            worker's lease to run out, say), and once the job is terminal.
        fraction:
          type: number
          format: double
          description: '`samples_done / samples_total`, in [0, 1].'
        samples_done:
          type: integer
          format: int64
          minimum: 0
        samples_total:
          type: integer
          format: int64
          minimum: 0
        units_done:
          type: integer
          format: int64
          minimum: 0
        units_total:
          type: integer
          format: int64
          minimum: 0
    Rect:
      type: object
      description: |-
        A pixel rectangle, half-open: `x0 <= x < x1`, `y0 <= y < y1`, with `y`
        growing downwards from the top row of the image.
      required:
      - x0
      - y0
      - x1
      - y1
      properties:
        x0:
          type: integer
          format: int32
          minimum: 0
        x1:
          type: integer
          format: int32
          minimum: 0
        y0:
          type: integer
          format: int32
          minimum: 0
        y1:
          type: integer
          format: int32
          minimum: 0
    RegisterWorker:
      type: object
      properties:
        name:
          type: string
          description: |-
            A label for people (host name, ...): at most 200 bytes, no control
            characters.
        renderer:
          type: string
          description: |-
            The worker's renderer id (`portalfarm --version`): it must equal
            the coordinator's, or the worker's samples would differ from the
            other workers' (DESIGN section 3). Missing counts as different.
        slots:
          type: integer
          format: int32
          description: Units the worker renders at once, 1 to 4096.
          maximum: 4096
          minimum: 1
      additionalProperties: false
    Registered:
      type: object
      description: |-
        The coordinator's answer to a registration: the worker's id and the
        timings it should follow.
      required:
      - worker_id
      - lease_ms
      - heartbeat_ms
      - poll_wait_ms
      properties:
        heartbeat_ms:
          type: integer
          format: int64
          description: How often to heartbeat a lease.
          minimum: 0
        lease_ms:
          type: integer
          format: int64
          description: How long a lease lasts without a heartbeat.
          minimum: 0
        poll_wait_ms:
          type: integer
          format: int64
          description: |-
            How long `POST /v1/worker/lease` waits for work before answering
            204: at most 600 000 (10 minutes).
          minimum: 0
        takes_stopping:
          type: boolean
          description: |-
            Whether lease releases may carry `stopping=true`. A coordinator
            built before it refuses the query, so a worker adds it only when
            told (as `takes_wait_ms`).
        takes_wait_ms:
          type: boolean
          description: |-
            Whether lease requests may carry `wait_ms`. A coordinator built
            before the field refuses it (lease requests deny unknown fields),
            and its answer lacks this one, so a worker sends `wait_ms` only
            when told: a newer worker got 400 to every lease request from an
            older coordinator of the same renderer, and never rendered.
        worker_id:
          type: string
    RenderSettings:
      type: object
      description: |-
        Fully resolved settings. `tile` and `samples_per_pass` decide only how
        work is split; they never change a byte of the image (DESIGN.md section 3).
      required:
      - width
      - height
      - spp
      - seed
      - tile
      - samples_per_pass
      - integrator
      - portal_light
      - portal_samples
      - max_depth
      - max_portal_depth
      properties:
        height:
          type: integer
          format: int32
          minimum: 0
        integrator:
          $ref: '#/components/schemas/IntegratorKind'
        max_depth:
          type: integer
          format: int32
          description: Surface bounces along a path.
          minimum: 0
        max_portal_depth:
          type: integer
          format: int32
          description: Portal traversals along a path, counted separately from bounces.
          minimum: 0
        portal_light:
          $ref: '#/components/schemas/PortalLight'
        portal_samples:
          type: integer
          format: int32
          description: Points sampled per portal per shading point (stochastic, naive, mis).
          minimum: 0
        samples_per_pass:
          type: integer
          format: int32
          description: Samples per work unit; the first pass gives an early full preview.
          minimum: 0
        seed:
          type: integer
          format: int64
          minimum: 0
        spp:
          type: integer
          format: int32
          description: Samples per pixel.
          minimum: 0
        tile:
          type: integer
          format: int32
          description: Tile edge in pixels.
          minimum: 0
        width:
          type: integer
          format: int32
          minimum: 0
    ResultBatchReply:
      type: object
      description: |-
        `POST /v1/worker/results` answer: one entry per result, in order, and
        the leases asked for with `?lease=N`.
      required:
      - results
      properties:
        leases:
          type: array
          items:
            $ref: '#/components/schemas/Lease'
        results:
          type: array
          items:
            $ref: '#/components/schemas/BatchItemReply'
    ResultReply:
      type: object
      required:
      - status
      properties:
        status:
          $ref: '#/components/schemas/ResultStatus'
    ResultStatus:
      type: string
      enum:
      - accepted
      - duplicate
      - discarded
    SampleRange:
      type: object
      description: Half-open range of sample indices `start..end`.
      required:
      - start
      - end
      properties:
        end:
          type: integer
          format: int32
          minimum: 0
        start:
          type: integer
          format: int32
          minimum: 0
    SceneList:
      type: object
      description: '`GET /v1/scenes` answer, by name.'
      required:
      - scenes
      properties:
        scenes:
          type: array
          items:
            $ref: '#/components/schemas/BundledScene'
    SettingsOverrides:
      type: object
      description: The options a user may set; `None` means "scene default, else built-in".
      properties:
        height:
          type:
          - integer
          - 'null'
          format: int32
          maximum: 16384
          minimum: 1
        integrator:
          oneOf:
          - type: 'null'
          - $ref: '#/components/schemas/IntegratorKind'
        max_depth:
          type:
          - integer
          - 'null'
          format: int32
          maximum: 64
          minimum: 0
        max_portal_depth:
          type:
          - integer
          - 'null'
          format: int32
          maximum: 32
          minimum: 0
        portal_light:
          oneOf:
          - type: 'null'
          - $ref: '#/components/schemas/PortalLight'
        portal_samples:
          type:
          - integer
          - 'null'
          format: int32
          maximum: 1024
          minimum: 1
        samples_per_pass:
          type:
          - integer
          - 'null'
          format: int32
          minimum: 1
        seed:
          type:
          - integer
          - 'null'
          format: int64
          minimum: 0
        spp:
          type:
          - integer
          - 'null'
          format: int32
          description: At most the server's `--max-spp` (65536 by default).
          minimum: 1
        tile:
          type:
          - integer
          - 'null'
          format: int32
          maximum: 4096
          minimum: 1
        width:
          type:
          - integer
          - 'null'
          format: int32
          maximum: 16384
          minimum: 1
      additionalProperties: false
    SubmitJob:
      type: object
      description: '`POST /v1/jobs` body.'
      required:
      - scene
      properties:
        name:
          type:
          - string
          - 'null'
          description: |-
            A label for people; defaults to empty. At most 1000 bytes, no
            control characters.
        priority:
          type: integer
          format: int32
          description: Higher is leased first; among equals the oldest job goes first.
        scene:
          type: string
          description: |-
            The scene: the `.obj`-extended text format, or its JSON form
            (`portalfarm convert`: what a scene with external files is sent as).
        settings:
          $ref: '#/components/schemas/SettingsOverrides'
          description: Render options; missing ones take the scene's defaults.
      additionalProperties: false
    Timings:
      type: object
      description: Wall-clock times, milliseconds since the Unix epoch.
      required:
      - created_ms
      properties:
        created_ms:
          type: integer
          format: int64
          minimum: 0
        finished_ms:
          type:
          - integer
          - 'null'
          format: int64
          minimum: 0
        render_seconds:
          type:
          - number
          - 'null'
          format: double
          description: Seconds from start to finish (or to now while running).
        started_ms:
          type:
          - integer
          - 'null'
          format: int64
          description: When the first unit was leased.
          minimum: 0
    WorkerList:
      type: object
      description: '`GET /v1/workers` answer, by name then id.'
      required:
      - workers
      properties:
        workers:
          type: array
          items:
            $ref: '#/components/schemas/WorkerView'
    WorkerState:
      type: string
      enum:
      - idle
      - rendering
      - stopping
      - offline
    WorkerView:
      type: object
      description: A worker as the coordinator sees it.
      required:
      - id
      - name
      - state
      - slots
      - current
      - units_done
      - samples_done
      - last_seen_seconds
      properties:
        current:
          type: array
          items:
            $ref: '#/components/schemas/CurrentUnit'
          description: The units it is rendering now.
        id:
          type: string
        last_seen_seconds:
          type: number
          format: double
          description: Seconds since the worker last called the coordinator.
        name:
          type: string
        samples_done:
          type: integer
          format: int64
          description: Pixel samples of those units.
          minimum: 0
        samples_per_second:
          type:
          - number
          - 'null'
          format: double
          description: |-
            Recent rate (pixel samples per second, lease to result), smoothed
            over its last units; absent before its first unit.
        slots:
          type: integer
          format: int32
          description: Units it renders at once.
          minimum: 0
        state:
          $ref: '#/components/schemas/WorkerState'
        units_done:
          type: integer
          format: int64
          description: Units whose results were merged.
          minimum: 0
  responses:
    BadQuery:
      description: A query parameter the route does not read
      content:
        application/json:
          schema:
            type: object
            description: Body of every error answer.
            required:
            - error
            - detail
            properties:
              detail:
                type: string
                description: What was wrong, for people.
              error:
                type: string
                description: A stable machine-readable code, e.g. `invalid_scene`.
              line:
                type:
                - integer
                - 'null'
                format: int32
                description: Line of the scene text at fault, for scene errors.
                minimum: 0
    BadQueryOrId:
      description: A query parameter the route does not read, or a malformed id
      content:
        application/json:
          schema:
            type: object
            description: Body of every error answer.
            required:
            - error
            - detail
            properties:
              detail:
                type: string
                description: What was wrong, for people.
              error:
                type: string
                description: A stable machine-readable code, e.g. `invalid_scene`.
              line:
                type:
                - integer
                - 'null'
                format: int32
                description: Line of the scene text at fault, for scene errors.
                minimum: 0
    Foreign:
      description: 'Only while the coordinator runs without tokens (on loopback): a browser request from another site (`Sec-Fetch-Site` other than `same-origin` or `none`), or a `Host` that is neither an IP address nor `localhost` (DNS rebinding; a proxy)'
      content:
        application/json:
          schema:
            type: object
            description: Body of every error answer.
            required:
            - error
            - detail
            properties:
              detail:
                type: string
                description: What was wrong, for people.
              error:
                type: string
                description: A stable machine-readable code, e.g. `invalid_scene`.
              line:
                type:
                - integer
                - 'null'
                format: int32
                description: Line of the scene text at fault, for scene errors.
                minimum: 0
    SlowBody:
      description: The body did not arrive within the body deadline (`--body-timeout-ms`)
      content:
        application/json:
          schema:
            type: object
            description: Body of every error answer.
            required:
            - error
            - detail
            properties:
              detail:
                type: string
                description: What was wrong, for people.
              error:
                type: string
                description: A stable machine-readable code, e.g. `invalid_scene`.
              line:
                type:
                - integer
                - 'null'
                format: int32
                description: Line of the scene text at fault, for scene errors.
                minimum: 0
    TooLarge:
      description: The body is longer than this route takes
      content:
        application/json:
          schema:
            type: object
            description: Body of every error answer.
            required:
            - error
            - detail
            properties:
              detail:
                type: string
                description: What was wrong, for people.
              error:
                type: string
                description: A stable machine-readable code, e.g. `invalid_scene`.
              line:
                type:
                - integer
                - 'null'
                format: int32
                description: Line of the scene text at fault, for scene errors.
                minimum: 0
    Unauthorized:
      description: 'No token, or not this route''s (`WWW-Authenticate: Bearer`; the same body whatever was wrong)'
      content:
        application/json:
          schema:
            type: object
            description: Body of every error answer.
            required:
            - error
            - detail
            properties:
              detail:
                type: string
                description: What was wrong, for people.
              error:
                type: string
                description: A stable machine-readable code, e.g. `invalid_scene`.
              line:
                type:
                - integer
                - 'null'
                format: int32
                description: Line of the scene text at fault, for scene errors.
                minimum: 0
    UnsupportedMedia:
      description: The body is not of the media type this route reads, or comes in a content coding
      content:
        application/json:
          schema:
            type: object
            description: Body of every error answer.
            required:
            - error
            - detail
            properties:
              detail:
                type: string
                description: What was wrong, for people.
              error:
                type: string
                description: A stable machine-readable code, e.g. `invalid_scene`.
              line:
                type:
                - integer
                - 'null'
                format: int32
                description: Line of the scene text at fault, for scene errors.
                minimum: 0
  securitySchemes:
    client_token:
      type: http
      scheme: bearer
      description: Required when the server was started with a token; always off-loopback.
    worker_token:
      type: http
      scheme: bearer
      description: Required when the server was started with a token; always off-loopback.
tags:
- name: jobs
  description: Submitting, watching and fetching render jobs; bundled scenes; workers' status
- name: worker
  description: 'The worker protocol: register, lease, heartbeat, result, release, leave'
- name: health
  description: Liveness, readiness, Prometheus metrics and this document
