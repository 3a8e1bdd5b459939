# The API replicas. State lives outside the pods: the gallery in PostgreSQL (each pod follows its change
# feed into an in-memory index), robot sessions in Redis; any pod can serve any frame of any session.
apiVersion: apps/v1
kind: Deployment
metadata:
  name: activeface
  labels:
    app.kubernetes.io/name: activeface
    app.kubernetes.io/component: api
spec:
  replicas: 3  # the HPA (hpa.yaml) owns this number once applied
  revisionHistoryLimit: 5
  selector:
    matchLabels:
      app.kubernetes.io/name: activeface
      app.kubernetes.io/component: api
  strategy:
    type: RollingUpdate
    rollingUpdate:
      # Never below the current capacity: a new pod must be ready before an old one goes. A new release
      # that cannot open the gallery (e.g. another embedder fingerprint) then stalls the rollout instead
      # of taking the service down.
      maxUnavailable: 0
      maxSurge: 1
  template:
    metadata:
      labels:
        app.kubernetes.io/name: activeface
        app.kubernetes.io/component: api
    spec:
      automountServiceAccountToken: false
      terminationGracePeriodSeconds: 30
      securityContext:
        runAsNonRoot: true
        runAsUser: 10001   # the Dockerfile's numeric USER
        runAsGroup: 10001
        fsGroup: 10001     # lets that user read the mounted key file (mode 0440)
        seccompProfile:
          type: RuntimeDefault
      topologySpreadConstraints:
        - maxSkew: 1
          topologyKey: kubernetes.io/hostname
          whenUnsatisfiable: ScheduleAnyway
          labelSelector:
            matchLabels:
              app.kubernetes.io/name: activeface
              app.kubernetes.io/component: api
      containers:
        - name: api
          image: activeface:0.1.0
          imagePullPolicy: IfNotPresent
          ports:
            - name: http
              containerPort: 8080
              protocol: TCP
          envFrom:
            - configMapRef:
                name: activeface-config
          env:
            - name: ACTIVEFACE_GALLERY_URL
              valueFrom:
                secretKeyRef:
                  name: activeface-secrets
                  key: gallery-url
            - name: ACTIVEFACE_SESSIONS_URL
              valueFrom:
                secretKeyRef:
                  name: activeface-secrets
                  key: sessions-url
          volumeMounts:
            - name: api-keys
              mountPath: /etc/activeface/keys
              readOnly: true
            - name: data
              mountPath: /data
            - name: tmp
              mountPath: /tmp
          # Models load and the gallery is read into memory before the server listens; a large gallery
          # can take a while, so start-up gets up to 2 minutes before liveness applies.
          startupProbe:
            httpGet:
              path: /healthz
              port: http
            periodSeconds: 2
            timeoutSeconds: 2
            failureThreshold: 60
          # Ready = models loaded and the index built. A PostgreSQL or Redis outage leaves /readyz at 200
          # with status "degraded" (deploy/README.md): recognition goes on from the in-memory index, so a
          # backend outage does not take every pod out of the Service at once.
          readinessProbe:
            httpGet:
              path: /readyz
              port: http
            periodSeconds: 5
            timeoutSeconds: 2
            failureThreshold: 2
          # Alive = the event loop answers; no dependency is checked, so an outage elsewhere never
          # restarts pods.
          livenessProbe:
            httpGet:
              path: /healthz
              port: http
            periodSeconds: 10
            timeoutSeconds: 3
            failureThreshold: 3
          lifecycle:
            # Give the endpoints controller time to take the pod out of the Service before SIGTERM, so
            # no robot frame is sent to a pod that has stopped listening.
            preStop:
              exec:
                command: ["sleep", "5"]
          # Measured: ~490 MiB resident per replica with the fixture gallery (models + synthesis +
          # threadpool); the index adds ~0.5 KiB per enrolled face. CPU request = what the HPA scales on.
          resources:
            requests:
              cpu: "1"
              memory: 768Mi
            limits:
              cpu: "2"
              memory: 1536Mi
          securityContext:
            allowPrivilegeEscalation: false
            readOnlyRootFilesystem: true
            capabilities:
              drop: ["ALL"]
      volumes:
        - name: api-keys
          secret:
            secretName: activeface-secrets
            defaultMode: 0440
            items:
              - key: api-keys
                path: api_keys
        # With the PostgreSQL gallery nothing durable is written here; it only has to be writable.
        - name: data
          emptyDir:
            sizeLimit: 1Gi
        - name: tmp
          emptyDir:
            sizeLimit: 256Mi
