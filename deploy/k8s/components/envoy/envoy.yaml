# Envoy in front of the AdaWAM Serve replicas: every request of a session
# goes to one replica, chosen by a consistent hash (ring hash) of the
# `x-session-id` header, which the SDKs send on every session-scoped call
# (HTTP header and gRPC metadata alike). Requests without it (create a
# session, model info) go to any replica. When a replica leaves the ring,
# only its sessions move, and with the Redis store (ADAWAM_REDIS_URL) the
# replica that receives one loads it from Redis.
#
# Replicas are found through the headless Service `adawam-replicas`
# (STRICT_DNS: one endpoint per ready pod). Health checks on /readyz and the
# gRPC health service take draining replicas off the ring before they stop.
#
# tests/python/test_deploy.py runs this file in a real Envoy with the two
# clusters pointed at local replicas, and checks the affinity.
admin:
  address:
    socket_address: { address: 127.0.0.1, port_value: 9901 }

static_resources:
  listeners:
    - name: http
      address:
        socket_address: { address: 0.0.0.0, port_value: 8080 }
      filter_chains:
        - filters:
            - name: envoy.filters.network.http_connection_manager
              typed_config:
                "@type": type.googleapis.com/envoy.extensions.filters.network.http_connection_manager.v3.HttpConnectionManager
                stat_prefix: adawam_http
                access_log:
                  - name: envoy.access_loggers.stdout
                    typed_config:
                      "@type": type.googleapis.com/envoy.extensions.access_loggers.stream.v3.StdoutAccessLog
                      log_format:
                        json_format:
                          time: "%START_TIME%"
                          method: "%REQ(:METHOD)%"
                          path: "%REQ(:PATH)%"
                          session_id: "%REQ(X-SESSION-ID)%"
                          status: "%RESPONSE_CODE%"
                          grpc_status: "%GRPC_STATUS%"
                          flags: "%RESPONSE_FLAGS%"
                          upstream: "%UPSTREAM_HOST%"
                          attempts: "%UPSTREAM_REQUEST_ATTEMPT_COUNT%"
                          duration_ms: "%DURATION%"
                codec_type: AUTO
                route_config:
                  name: http
                  virtual_hosts:
                    - name: adawam
                      domains: ["*"]
                      routes:
                        - match: { prefix: "/" }
                          route:
                            cluster: adawam_http
                            timeout: 60s
                            hash_policy:
                              - header: { header_name: x-session-id }
                            retry_policy:
                              # Only answers that leave the session unchanged:
                              # no connection, or 503 (draining, store down).
                              retry_on: connect-failure,refused-stream,retriable-status-codes
                              retriable_status_codes: [503]
                              num_retries: 3
                              retry_host_predicate:
                                - name: envoy.retry_host_predicates.previous_hosts
                                  typed_config:
                                    "@type": type.googleapis.com/envoy.extensions.retry.host.previous_hosts.v3.PreviousHostsPredicate
                              # With a consistent hash, each host re-selection
                              # walks to the next ring entry, which often belongs
                              # to the same (dead) replica: allow many.
                              host_selection_retry_max_attempts: 16
                http_filters:
                  - name: envoy.filters.http.router
                    typed_config:
                      "@type": type.googleapis.com/envoy.extensions.filters.http.router.v3.Router
    - name: grpc
      address:
        socket_address: { address: 0.0.0.0, port_value: 50051 }
      filter_chains:
        - filters:
            - name: envoy.filters.network.http_connection_manager
              typed_config:
                "@type": type.googleapis.com/envoy.extensions.filters.network.http_connection_manager.v3.HttpConnectionManager
                stat_prefix: adawam_grpc
                access_log:
                  - name: envoy.access_loggers.stdout
                    typed_config:
                      "@type": type.googleapis.com/envoy.extensions.access_loggers.stream.v3.StdoutAccessLog
                      log_format:
                        json_format:
                          time: "%START_TIME%"
                          method: "%REQ(:METHOD)%"
                          path: "%REQ(:PATH)%"
                          session_id: "%REQ(X-SESSION-ID)%"
                          status: "%RESPONSE_CODE%"
                          grpc_status: "%GRPC_STATUS%"
                          flags: "%RESPONSE_FLAGS%"
                          upstream: "%UPSTREAM_HOST%"
                          attempts: "%UPSTREAM_REQUEST_ATTEMPT_COUNT%"
                          duration_ms: "%DURATION%"
                codec_type: HTTP2
                route_config:
                  name: grpc
                  virtual_hosts:
                    - name: adawam
                      domains: ["*"]
                      routes:
                        - match: { prefix: "/" }
                          route:
                            cluster: adawam_grpc
                            # ActStream lives as long as the episode; clients set deadlines.
                            timeout: 0s
                            hash_policy:
                              - header: { header_name: x-session-id }
                            retry_policy:
                              retry_on: connect-failure,refused-stream,unavailable
                              num_retries: 3
                              retry_host_predicate:
                                - name: envoy.retry_host_predicates.previous_hosts
                                  typed_config:
                                    "@type": type.googleapis.com/envoy.extensions.retry.host.previous_hosts.v3.PreviousHostsPredicate
                              # With a consistent hash, each host re-selection
                              # walks to the next ring entry, which often belongs
                              # to the same (dead) replica: allow many.
                              host_selection_retry_max_attempts: 16
                http_filters:
                  - name: envoy.filters.http.router
                    typed_config:
                      "@type": type.googleapis.com/envoy.extensions.filters.http.router.v3.Router
    - name: openpi
      # One WebSocket connection is one session, so the connection itself
      # is the affinity; new connections go to the least busy replica.
      address:
        socket_address: { address: 0.0.0.0, port_value: 8000 }
      filter_chains:
        - filters:
            - name: envoy.filters.network.http_connection_manager
              typed_config:
                "@type": type.googleapis.com/envoy.extensions.filters.network.http_connection_manager.v3.HttpConnectionManager
                stat_prefix: adawam_openpi
                access_log:
                  - name: envoy.access_loggers.stdout
                    typed_config:
                      "@type": type.googleapis.com/envoy.extensions.access_loggers.stream.v3.StdoutAccessLog
                      log_format:
                        json_format:
                          time: "%START_TIME%"
                          method: "%REQ(:METHOD)%"
                          path: "%REQ(:PATH)%"
                          session_id: "%REQ(X-SESSION-ID)%"
                          status: "%RESPONSE_CODE%"
                          grpc_status: "%GRPC_STATUS%"
                          flags: "%RESPONSE_FLAGS%"
                          upstream: "%UPSTREAM_HOST%"
                          attempts: "%UPSTREAM_REQUEST_ATTEMPT_COUNT%"
                          duration_ms: "%DURATION%"
                upgrade_configs:
                  - upgrade_type: websocket
                route_config:
                  name: openpi
                  virtual_hosts:
                    - name: adawam
                      domains: ["*"]
                      routes:
                        - match: { prefix: "/" }
                          route:
                            cluster: adawam_openpi
                            timeout: 0s
                            idle_timeout: 600s
                http_filters:
                  - name: envoy.filters.http.router
                    typed_config:
                      "@type": type.googleapis.com/envoy.extensions.filters.http.router.v3.Router

  clusters:
    - name: adawam_http
      type: STRICT_DNS
      dns_lookup_family: V4_ONLY
      lb_policy: RING_HASH
      # A replica that refuses connections (killed, OOM) leaves the ring at
      # once instead of at the next failed health check.
      outlier_detection:
        split_external_local_origin_errors: true
        consecutive_local_origin_failure: 1
        base_ejection_time: 10s
        max_ejection_percent: 50
      ring_hash_lb_config: { minimum_ring_size: 1024 }
      connect_timeout: 1s
      load_assignment:
        cluster_name: adawam_http
        endpoints:
          - lb_endpoints:
              - endpoint:
                  address:
                    socket_address: { address: adawam-replicas, port_value: 8080 }
      health_checks:
        - timeout: 1s
          interval: 2s
          unhealthy_threshold: 1
          healthy_threshold: 1
          http_health_check: { path: /readyz }
    - name: adawam_grpc
      type: STRICT_DNS
      dns_lookup_family: V4_ONLY
      lb_policy: RING_HASH
      # A replica that refuses connections (killed, OOM) leaves the ring at
      # once instead of at the next failed health check.
      outlier_detection:
        split_external_local_origin_errors: true
        consecutive_local_origin_failure: 1
        base_ejection_time: 10s
        max_ejection_percent: 50
      ring_hash_lb_config: { minimum_ring_size: 1024 }
      connect_timeout: 1s
      typed_extension_protocol_options:
        envoy.extensions.upstreams.http.v3.HttpProtocolOptions:
          "@type": type.googleapis.com/envoy.extensions.upstreams.http.v3.HttpProtocolOptions
          explicit_http_config:
            http2_protocol_options: {}
      load_assignment:
        cluster_name: adawam_grpc
        endpoints:
          - lb_endpoints:
              - endpoint:
                  address:
                    socket_address: { address: adawam-replicas, port_value: 50051 }
      health_checks:
        - timeout: 1s
          interval: 2s
          unhealthy_threshold: 1
          healthy_threshold: 1
          grpc_health_check: {}
    - name: adawam_openpi
      type: STRICT_DNS
      dns_lookup_family: V4_ONLY
      lb_policy: LEAST_REQUEST
      connect_timeout: 1s
      load_assignment:
        cluster_name: adawam_openpi
        endpoints:
          - lb_endpoints:
              - endpoint:
                  address:
                    socket_address: { address: adawam-replicas, port_value: 8000 }
      health_checks:
        - timeout: 1s
          interval: 2s
          unhealthy_threshold: 1
          healthy_threshold: 1
          http_health_check: { path: /healthz }
