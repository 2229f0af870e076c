//! The deployment files under `docker/` agree with the server they deploy: probe paths are real
//! routes, ports match the image's, the security settings a cluster relies on are there, the
//! objects reference each other by the right names and labels, the autoscaling metric is one the
//! server exports, and every `serve` flag and `SURGSCENE_*` variable they use exists.
//! No Docker engine or cluster is needed: the files are parsed, not applied.

mod common;

use std::collections::BTreeSet;
use std::path::{Path, PathBuf};
use std::sync::Arc;

use yaml_rust2::{Yaml, YamlLoader};

const CONTAINER_PORT: i64 = 8080;

fn root() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
}

fn docker_dir() -> PathBuf {
    root().join("docker")
}

/// Every file under `dir`, recursively, sorted.
fn files_under(dir: &Path) -> Vec<PathBuf> {
    let mut out = Vec::new();
    let mut todo = vec![dir.to_path_buf()];
    while let Some(d) = todo.pop() {
        for entry in std::fs::read_dir(&d).unwrap_or_else(|e| panic!("reading {}: {e}", d.display())) {
            let p = entry.unwrap().path();
            if p.is_dir() {
                todo.push(p);
            } else {
                out.push(p);
            }
        }
    }
    out.sort();
    out
}

fn is_yaml(p: &Path) -> bool {
    matches!(p.extension().and_then(|e| e.to_str()), Some("yaml" | "yml"))
}

fn read(p: &Path) -> String {
    std::fs::read_to_string(p).unwrap_or_else(|e| panic!("reading {}: {e}", p.display()))
}

fn load_yaml(p: &Path) -> Vec<Yaml> {
    YamlLoader::load_from_str(&read(p)).unwrap_or_else(|e| panic!("{}: invalid YAML: {e}", p.display()))
}

fn one_doc(p: &Path) -> Yaml {
    let mut docs = load_yaml(p);
    assert_eq!(docs.len(), 1, "{}: expected one YAML document", p.display());
    docs.remove(0)
}

fn text<'a>(y: &'a Yaml, what: &str) -> &'a str {
    y.as_str().unwrap_or_else(|| panic!("{what}: expected a string, found {y:?}"))
}

fn list<'a>(y: &'a Yaml, what: &str) -> &'a [Yaml] {
    y.as_vec().unwrap_or_else(|| panic!("{what}: expected a list, found {y:?}"))
}

/// A YAML mapping of string → string (labels, selectors) as a set of pairs.
fn labels(y: &Yaml, what: &str) -> BTreeSet<(String, String)> {
    let h = y.as_hash().unwrap_or_else(|| panic!("{what}: expected a mapping, found {y:?}"));
    h.iter().map(|(k, v)| (text(k, what).to_string(), text(v, what).to_string())).collect()
}

/// The Kubernetes objects of the CPU base, by kind (each kind once).
struct Base {
    docs: Vec<(PathBuf, Yaml)>,
}

impl Base {
    fn load() -> Self {
        let dir = docker_dir().join("k8s/base");
        let mut docs = Vec::new();
        for p in files_under(&dir).into_iter().filter(|p| is_yaml(p)) {
            for d in load_yaml(&p) {
                docs.push((p.clone(), d));
            }
        }
        Base { docs }
    }

    fn kind(&self, kind: &str) -> &Yaml {
        let found: Vec<_> = self.docs.iter().filter(|(_, d)| d["kind"].as_str() == Some(kind)).collect();
        assert_eq!(found.len(), 1, "docker/k8s/base: expected exactly one {kind}, found {}", found.len());
        &found[0].1
    }

    fn deployment(&self) -> &Yaml {
        self.kind("Deployment")
    }

    fn container(&self) -> &Yaml {
        let cs = list(&self.deployment()["spec"]["template"]["spec"]["containers"], "Deployment containers");
        assert_eq!(cs.len(), 1, "the Deployment runs one container");
        &cs[0]
    }

    fn pod_labels(&self) -> BTreeSet<(String, String)> {
        labels(&self.deployment()["spec"]["template"]["metadata"]["labels"], "Deployment pod labels")
    }
}

/// A port given as a number or as the name of one of the container's ports, as a number.
fn resolve_port(port: &Yaml, container: &Yaml) -> i64 {
    if let Some(n) = port.as_i64() {
        return n;
    }
    let name = text(port, "port");
    list(&container["ports"], "container ports")
        .iter()
        .find(|p| p["name"].as_str() == Some(name))
        .and_then(|p| p["containerPort"].as_i64())
        .unwrap_or_else(|| panic!("port name {name:?} is not a port of the container"))
}

fn get_routes() -> BTreeSet<&'static str> {
    surgscene::server::ROUTES.iter().filter(|(m, _)| *m == "get").map(|(_, p)| *p).collect()
}

/// The flags and environment variables `surgscene serve --help` lists, from the real binary.
struct ServeHelp {
    flags: BTreeSet<String>,
    env: BTreeSet<String>,
}

impl ServeHelp {
    fn load() -> Self {
        let out = std::process::Command::new(env!("CARGO_BIN_EXE_surgscene")).args(["serve", "--help"]).output().expect("running surgscene");
        assert!(out.status.success(), "surgscene serve --help failed: {}", String::from_utf8_lossy(&out.stderr));
        let help = String::from_utf8(out.stdout).unwrap();
        let words = help.split(|c: char| c.is_whitespace() || c == '[' || c == ']' || c == ',');
        let flags = words.clone().filter(|w| w.starts_with("--")).map(String::from).collect();
        let env = words.filter_map(|w| w.strip_suffix('=')).filter(|w| w.starts_with("SURGSCENE_")).map(String::from).collect();
        ServeHelp { flags, env }
    }

    fn check_flags<'a>(&self, args: impl IntoIterator<Item = &'a str>, where_: &str) {
        for a in args.into_iter().filter(|a| a.starts_with("--")) {
            let flag = a.split('=').next().unwrap();
            assert!(self.flags.contains(flag), "{where_}: `{flag}` is not a `surgscene serve` flag (known: {:?})", self.flags);
        }
    }
}

/// Every `SURGSCENE_…` name written in `text`.
fn surgscene_vars(text: &str) -> BTreeSet<String> {
    let mut out = BTreeSet::new();
    let mut rest = text;
    while let Some(i) = rest.find("SURGSCENE_") {
        let tail = &rest[i..];
        let end = tail.find(|c: char| !(c.is_ascii_uppercase() || c.is_ascii_digit() || c == '_')).unwrap_or(tail.len());
        // `SURGSCENE_*` in prose names the family, not a variable.
        if end > "SURGSCENE_".len() {
            out.insert(tail[..end].to_string());
        }
        rest = &tail[end..];
    }
    out
}

/// One instruction of a Dockerfile, continuation lines joined.
#[derive(Debug)]
struct Instruction {
    keyword: String,
    args: String,
}

/// The stages of a Dockerfile (each starting at its `FROM`). Enough of the syntax for these
/// files: comments, parser directives, `\` continuations.
fn dockerfile_stages(path: &Path) -> Vec<Vec<Instruction>> {
    let mut logical = Vec::new();
    let mut current = String::new();
    for line in read(path).lines() {
        let trimmed = line.trim();
        if current.is_empty() && (trimmed.is_empty() || trimmed.starts_with('#')) {
            continue;
        }
        if trimmed.starts_with('#') {
            continue; // a comment inside a continued instruction
        }
        match trimmed.strip_suffix('\\') {
            Some(head) => {
                current.push_str(head);
                current.push(' ');
            }
            None => {
                current.push_str(trimmed);
                logical.push(std::mem::take(&mut current));
            }
        }
    }
    assert!(current.is_empty(), "{}: the last instruction ends with a `\\`", path.display());
    let mut stages: Vec<Vec<Instruction>> = Vec::new();
    for l in logical {
        let (kw, args) = l.split_once(char::is_whitespace).unwrap_or((&l, ""));
        let ins = Instruction { keyword: kw.to_ascii_uppercase(), args: args.trim().to_string() };
        if ins.keyword == "FROM" {
            stages.push(Vec::new());
        }
        match stages.last_mut() {
            Some(s) => s.push(ins),
            // Only global ARGs may come before the first FROM.
            None => assert_eq!(ins.keyword, "ARG", "{}: `{}` before the first FROM", path.display(), ins.keyword),
        }
    }
    stages
}

/// `ENV A=1 B=2` pairs of a stage (the `KEY=VALUE` form only, which these files use).
fn stage_env(stage: &[Instruction]) -> Vec<(String, String)> {
    stage
        .iter()
        .filter(|i| i.keyword == "ENV")
        .flat_map(|i| i.args.split_whitespace().map(|kv| kv.split_once('=').expect("ENV KEY=VALUE")).map(|(k, v)| (k.to_string(), v.to_string())).collect::<Vec<_>>())
        .collect()
}

/// The arguments of a JSON-form `CMD`/`ENTRYPOINT`.
fn exec_form(args: &str) -> Vec<String> {
    serde_json::from_str(args).unwrap_or_else(|e| panic!("`{args}` is not the JSON exec form: {e}"))
}

fn check_dockerfile(name: &str, features: &str, help: &ServeHelp) {
    let path = docker_dir().join(name);
    let stages = dockerfile_stages(&path);
    assert!(stages.len() >= 2, "{name}: a multi-stage build (builder + runtime), found {} stage(s)", stages.len());
    let build = stages[..stages.len() - 1].iter().flatten().filter(|i| i.keyword == "RUN").map(|i| i.args.as_str()).collect::<Vec<_>>().join("\n");
    assert!(build.contains("cargo build --release --locked"), "{name}: the builder runs `cargo build --release --locked`");
    assert!(build.contains(features), "{name}: the builder builds with `{features}`");
    let last = stages.last().unwrap();
    let user = last.iter().rev().find(|i| i.keyword == "USER").unwrap_or_else(|| panic!("{name}: the final stage sets a USER"));
    let uid = user.args.split(':').next().unwrap();
    assert!(uid != "root" && uid != "0", "{name}: the final stage runs as root ({})", user.args);
    let exposed: Vec<&str> = last.iter().filter(|i| i.keyword == "EXPOSE").flat_map(|i| i.args.split_whitespace()).collect();
    assert!(exposed.iter().any(|p| p.split('/').next() == Some(&CONTAINER_PORT.to_string()[..])), "{name}: EXPOSE {CONTAINER_PORT}, found {exposed:?}");
    let health = last.iter().find(|i| i.keyword == "HEALTHCHECK").unwrap_or_else(|| panic!("{name}: the final stage has a HEALTHCHECK"));
    assert!(health.args.contains(&format!(":{CONTAINER_PORT}/readyz")), "{name}: the HEALTHCHECK asks /readyz on {CONTAINER_PORT}: {}", health.args);
    assert!(get_routes().contains("/readyz"));
    let env = stage_env(last);
    let addr = env.iter().find(|(k, _)| k == "SURGSCENE_ADDR").map(|(_, v)| v.as_str()).unwrap_or_else(|| panic!("{name}: ENV SURGSCENE_ADDR"));
    assert_eq!(addr, format!("0.0.0.0:{CONTAINER_PORT}"), "{name}: listen on every interface at the exposed port");
    let weights = env.iter().find(|(k, _)| k == "SURGSCENE_WEIGHTS").map(|(_, v)| v.trim_end_matches('/').to_string()).expect("ENV SURGSCENE_WEIGHTS");
    assert!(
        last.iter().any(|i| i.keyword == "COPY" && i.args.starts_with("weights/") && i.args.trim_end_matches('/').ends_with(&weights)),
        "{name}: weights/ is copied to SURGSCENE_WEIGHTS ({weights})"
    );
    for i in stages.iter().flatten().filter(|i| i.keyword == "ENV" || i.keyword == "ARG") {
        assert!(!i.args.contains("SURGSCENE_API_KEY"), "{name}: an API key must never be baked into the image: {} {}", i.keyword, i.args);
    }
    for (k, _) in env.iter().filter(|(k, _)| k.starts_with("SURGSCENE_")) {
        assert!(help.env.contains(k), "{name}: ENV {k} is not read by `surgscene serve`");
    }
    let entry = exec_form(&last.iter().rev().find(|i| i.keyword == "ENTRYPOINT").expect("ENTRYPOINT").args);
    let cmd = exec_form(&last.iter().rev().find(|i| i.keyword == "CMD").expect("CMD").args);
    assert!(entry[0].ends_with("/surgscene"), "{name}: the entrypoint is the surgscene binary");
    assert_eq!(cmd.first().map(String::as_str), Some("serve"), "{name}: the default command is `serve`");
    help.check_flags(cmd.iter().map(String::as_str), name);
}

#[test]
fn dockerfiles_are_multi_stage_non_root_and_probe_readyz() {
    let help = ServeHelp::load();
    check_dockerfile("Dockerfile", "--release", &help);
    check_dockerfile("Dockerfile.cuda", "--features cuda", &help);
    // The CUDA image runs the model on its GPU; the plain one leaves `--device` at cpu.
    let device = |name: &str| {
        let stages = dockerfile_stages(&docker_dir().join(name));
        stage_env(stages.last().unwrap()).into_iter().find(|(k, _)| k == "SURGSCENE_DEVICE").map(|(_, v)| v)
    };
    assert_eq!(device("Dockerfile.cuda").as_deref(), Some("cuda"));
    assert!(matches!(device("Dockerfile").as_deref(), None | Some("cpu")));
}

#[test]
fn every_yaml_file_under_docker_parses_and_k8s_objects_are_typed() {
    let files: Vec<_> = files_under(&docker_dir()).into_iter().filter(|p| is_yaml(p)).collect();
    assert!(files.len() >= 10, "expected the compose, Prometheus and k8s files, found {files:?}");
    for p in &files {
        let docs = load_yaml(p);
        assert!(!docs.is_empty(), "{}: empty", p.display());
        let in_k8s = p.strip_prefix(docker_dir().join("k8s")).is_ok();
        // Helm values for prometheus-adapter are not a Kubernetes object.
        if in_k8s && !p.ends_with("prometheus-adapter-rules.yaml") {
            for d in &docs {
                text(&d["apiVersion"], &format!("{}: apiVersion", p.display()));
                text(&d["kind"], &format!("{}: kind", p.display()));
            }
        }
    }
}

#[test]
fn deployment_probes_ports_security_and_secrets() {
    let base = Base::load();
    let c = base.container();
    let port = list(&c["ports"], "container ports").iter().find(|p| p["name"].as_str() == Some("http")).expect("a port named http");
    assert_eq!(port["containerPort"].as_i64(), Some(CONTAINER_PORT));
    let routes = get_routes();
    for (probe, expected) in [("readinessProbe", "/readyz"), ("livenessProbe", "/healthz"), ("startupProbe", "/healthz")] {
        let get = &c[probe]["httpGet"];
        let path = text(&get["path"], probe);
        assert!(routes.contains(path), "{probe}: {path} is not a GET route of the server ({routes:?})");
        assert_eq!(path, expected, "{probe}");
        assert_eq!(resolve_port(&get["port"], c), CONTAINER_PORT, "{probe} port");
    }
    let pod_sc = &base.deployment()["spec"]["template"]["spec"]["securityContext"];
    let sc = &c["securityContext"];
    assert!(pod_sc["runAsNonRoot"].as_bool() == Some(true) || sc["runAsNonRoot"].as_bool() == Some(true), "runAsNonRoot");
    assert!(pod_sc["runAsUser"].as_i64().is_some_and(|u| u != 0), "a numeric non-root runAsUser (the kubelet checks it)");
    assert_eq!(sc["readOnlyRootFilesystem"].as_bool(), Some(true));
    assert_eq!(sc["allowPrivilegeEscalation"].as_bool(), Some(false));
    for bound in ["requests", "limits"] {
        for res in ["cpu", "memory"] {
            assert!(!c["resources"][bound][res].is_badvalue(), "resources.{bound}.{res} is set");
        }
    }
    let env = list(&c["env"], "env");
    let var = |name: &str| env.iter().find(|e| e["name"].as_str() == Some(name));
    assert_eq!(var("SURGSCENE_ADDR").map(|e| text(&e["value"], "SURGSCENE_ADDR")), Some(&format!("0.0.0.0:{CONTAINER_PORT}")[..]));
    if let Some(key) = var("SURGSCENE_API_KEY") {
        assert!(key["value"].is_badvalue(), "SURGSCENE_API_KEY must come from a Secret, not a literal");
    }
    // The keys file lies in a mount of a Secret volume.
    let keys_file = text(&var("SURGSCENE_API_KEYS_FILE").expect("SURGSCENE_API_KEYS_FILE")["value"], "keys file");
    let volumes = list(&base.deployment()["spec"]["template"]["spec"]["volumes"], "volumes");
    let volume = |name: &str| volumes.iter().find(|v| v["name"].as_str() == Some(name)).unwrap_or_else(|| panic!("no volume {name}"));
    let mounts = list(&c["volumeMounts"], "volumeMounts");
    let keys_mount = mounts.iter().find(|m| keys_file.starts_with(&format!("{}/", text(&m["mountPath"], "mountPath")))).expect("a mount holding the keys file");
    assert!(!volume(text(&keys_mount["name"], "mount name"))["secret"]["secretName"].is_badvalue(), "the keys file comes from a Secret");
    // The report store: the PVC of pvc.yaml at /var/lib/surgscene.
    let reports = mounts.iter().find(|m| m["mountPath"].as_str() == Some("/var/lib/surgscene")).expect("a mount at /var/lib/surgscene");
    let claim = text(&volume(text(&reports["name"], "mount name"))["persistentVolumeClaim"]["claimName"], "claimName");
    assert_eq!(claim, text(&base.kind("PersistentVolumeClaim")["metadata"]["name"], "PVC name"));
    // The Deployment selects its own pods.
    let selector = labels(&base.deployment()["spec"]["selector"]["matchLabels"], "Deployment selector");
    assert!(selector.is_subset(&base.pod_labels()), "the Deployment selector matches its pod labels");
}

#[test]
fn service_hpa_pdb_and_ingress_reference_the_deployment() {
    let base = Base::load();
    let pods = base.pod_labels();
    let dep_name = text(&base.deployment()["metadata"]["name"], "Deployment name");

    let svc = base.kind("Service");
    assert_eq!(svc["spec"]["sessionAffinity"].as_str(), Some("ClientIP"), "a stream's connections stay on one replica");
    assert!(labels(&svc["spec"]["selector"], "Service selector").is_subset(&pods), "the Service selects the Deployment's pods");
    let svc_ports = list(&svc["spec"]["ports"], "Service ports");
    for p in svc_ports {
        assert_eq!(resolve_port(&p["targetPort"], base.container()), CONTAINER_PORT, "Service targetPort");
    }

    let hpa = base.kind("HorizontalPodAutoscaler");
    assert_eq!(hpa["apiVersion"].as_str(), Some("autoscaling/v2"));
    let target = &hpa["spec"]["scaleTargetRef"];
    assert_eq!((target["kind"].as_str(), target["name"].as_str(), target["apiVersion"].as_str()), (Some("Deployment"), Some(dep_name), Some("apps/v1")));
    let min = hpa["spec"]["minReplicas"].as_i64().expect("minReplicas");
    assert!(min <= hpa["spec"]["maxReplicas"].as_i64().expect("maxReplicas"));
    let metrics = list(&hpa["spec"]["metrics"], "HPA metrics");
    assert!(metrics.iter().all(|m| m["type"].as_str() == Some("Pods")), "the HPA scales on a Pods metric");

    let pdb = base.kind("PodDisruptionBudget");
    assert!(labels(&pdb["spec"]["selector"]["matchLabels"], "PDB selector").is_subset(&pods), "the PDB selects the Deployment's pods");
    let min_available = pdb["spec"]["minAvailable"].as_i64().expect("minAvailable as a number");
    assert!(min_available < min, "minAvailable ({min_available}) below the HPA's minReplicas ({min}), or no node could ever be drained");

    let ing = base.kind("Ingress");
    let tls = list(&ing["spec"]["tls"], "Ingress tls");
    assert!(tls.iter().all(|t| !t["secretName"].is_badvalue()), "TLS terminates at the Ingress with a certificate Secret");
    let svc_name = text(&svc["metadata"]["name"], "Service name");
    let port_names: BTreeSet<&str> = svc_ports.iter().filter_map(|p| p["name"].as_str()).collect();
    for rule in list(&ing["spec"]["rules"], "Ingress rules") {
        for path in list(&rule["http"]["paths"], "Ingress paths") {
            let backend = &path["backend"]["service"];
            assert_eq!(backend["name"].as_str(), Some(svc_name), "Ingress backend");
            assert!(port_names.contains(text(&backend["port"]["name"], "backend port")), "Ingress backend port is a Service port");
            let prefix = text(&path["path"], "Ingress path");
            assert!(surgscene::server::ROUTES.iter().any(|(_, r)| r.starts_with(prefix)), "Ingress path {prefix} reaches a route");
        }
    }

    // kustomize lists every object file, and they exist.
    let kust = one_doc(&docker_dir().join("k8s/base/kustomization.yaml"));
    let listed: BTreeSet<PathBuf> = list(&kust["resources"], "resources").iter().map(|r| docker_dir().join("k8s/base").join(text(r, "resource"))).collect();
    let present: BTreeSet<PathBuf> = base.docs.iter().map(|(p, _)| p.clone()).filter(|p| !p.ends_with("kustomization.yaml")).collect();
    assert_eq!(listed, present, "kustomization.yaml lists exactly the base objects");
}

#[test]
fn gpu_overlay_asks_for_one_gpu_for_the_deployment() {
    let base = Base::load();
    let dir = docker_dir().join("k8s/gpu");
    let kust = one_doc(&dir.join("kustomization.yaml"));
    assert_eq!(list(&kust["resources"], "resources").iter().map(|r| text(r, "resource")).collect::<Vec<_>>(), ["../base"]);
    let patches = list(&kust["patches"], "patches");
    assert_eq!(patches.len(), 1);
    assert_eq!(patches[0]["target"]["name"].as_str(), base.deployment()["metadata"]["name"].as_str());
    let patch = one_doc(&dir.join(text(&patches[0]["path"], "patch path")));
    let c = &list(&patch["spec"]["template"]["spec"]["containers"], "patch containers")[0];
    assert_eq!(c["name"].as_str(), base.container()["name"].as_str(), "the patch names the base container");
    assert_eq!(c["resources"]["limits"]["nvidia.com/gpu"].as_i64(), Some(1));
}

#[test]
fn compose_and_prometheus_target_the_server() {
    let help = ServeHelp::load();
    let compose = one_doc(&docker_dir().join("compose.yaml"));
    let server = &compose["services"]["surgscene"];
    assert_eq!(server["build"]["dockerfile"].as_str(), Some("docker/Dockerfile"));
    let test: Vec<&str> = list(&server["healthcheck"]["test"], "healthcheck").iter().map(|t| text(t, "healthcheck")).collect();
    assert!(test.iter().any(|t| t.ends_with(&format!(":{CONTAINER_PORT}/readyz"))), "compose healthcheck asks /readyz: {test:?}");
    assert!(server["restart"].as_str().is_some(), "a restart policy");
    let ports: Vec<&str> = list(&server["ports"], "ports").iter().map(|p| text(p, "port")).collect();
    assert!(ports.iter().any(|p| p.ends_with(&format!(":{CONTAINER_PORT}"))), "publishes the container port: {ports:?}");
    let env = server["environment"].as_hash().expect("environment as a mapping");
    for (k, v) in env {
        let k = text(k, "environment key");
        assert!(k != "SURGSCENE_API_KEY", "compose takes keys from a secrets file, not a literal ({v:?})");
        assert!(help.env.contains(k), "compose: {k} is not read by `surgscene serve`");
    }
    assert!(list(&server["volumes"], "volumes").iter().any(|v| v["target"].as_str() == Some("/opt/surgscene/weights")), "a weights volume");

    let prom = one_doc(&docker_dir().join("prometheus.yml"));
    let job = &list(&prom["scrape_configs"], "scrape_configs")[0];
    assert!(get_routes().contains(text(&job["metrics_path"], "metrics_path")));
    assert!(!job["authorization"]["credentials_file"].is_badvalue(), "/metrics is protected: Prometheus sends a key");
    let targets: Vec<&str> = list(&job["static_configs"][0]["targets"], "targets").iter().map(|t| text(t, "target")).collect();
    assert_eq!(targets, [format!("surgscene:{CONTAINER_PORT}")]);
    let secrets: Vec<&str> = list(&compose["services"]["prometheus"]["secrets"], "prometheus secrets").iter().map(|s| text(s, "secret")).collect();
    let cred = text(&job["authorization"]["credentials_file"], "credentials_file");
    assert!(secrets.iter().any(|s| cred == format!("/run/secrets/{s}")), "the credentials file is a compose secret of Prometheus");
}

#[test]
fn every_flag_and_env_var_used_exists_in_serve_help() {
    let help = ServeHelp::load();
    assert!(help.flags.contains("--api-keys-file") && help.env.contains("SURGSCENE_ADDR"), "the help parser found the known options");
    let mut used = BTreeSet::new();
    for p in files_under(&docker_dir()).into_iter().chain([root().join("docs/DEPLOY.md")]) {
        used.extend(surgscene_vars(&read(&p)));
    }
    for v in &used {
        assert!(help.env.contains(v), "`{v}` is used in docker/ or docs/DEPLOY.md but `surgscene serve` does not read it");
    }
    assert!(used.len() >= 5, "expected the deployment files to configure the server, found {used:?}");
    let base = Base::load();
    let args: Vec<&str> = list(&base.container()["args"], "container args").iter().map(|a| text(a, "arg")).collect();
    assert_eq!(args.first(), Some(&"serve"));
    help.check_flags(args, "k8s Deployment args");
}

/// The HPA's metric and the adapter rule name a metric the running server exports.
#[tokio::test]
async fn autoscaling_metric_is_exported_by_the_server() {
    let base = Base::load();
    let hpa = base.kind("HorizontalPodAutoscaler");
    let name = text(&list(&hpa["spec"]["metrics"], "HPA metrics")[0]["pods"]["metric"]["name"], "metric name").to_string();
    let rules = one_doc(&docker_dir().join("k8s/prometheus-adapter-rules.yaml"));
    let rule = &list(&rules["rules"]["custom"], "adapter rules")[0];
    assert!(text(&rule["seriesQuery"], "seriesQuery").starts_with(&format!("{name}{{")), "the adapter reads {name}");
    assert_eq!(rule["name"]["as"].as_str(), Some(&name[..]), "the adapter exposes it under the HPA's name");
    let monitor = one_doc(&docker_dir().join("k8s/servicemonitor.yaml"));
    assert!(get_routes().contains(text(&monitor["spec"]["endpoints"][0]["path"], "ServiceMonitor path")));

    let srv = common::start_server(Arc::new(common::TestModel::instant()), common::test_config()).await;
    let body = reqwest::get(srv.url("/metrics")).await.unwrap().text().await.unwrap();
    srv.stop().await.unwrap();
    assert!(body.contains(&format!("# TYPE {name} gauge\n")), "/metrics has no gauge {name}:\n{body}");
    assert!(body.lines().any(|l| l.split_whitespace().next() == Some(&name[..])), "/metrics has a sample of {name} for every pod");
}
