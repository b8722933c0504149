//! TLS on both ports with certificates made here (rcgen): curl and Python's
//! grpcio trust the CA, plain HTTP to the TLS port fails; with a client CA,
//! a robot's certificate stands for its token and a client without one is
//! refused.

#![allow(clippy::unwrap_used, clippy::expect_used)]

use crate::common;

use std::path::PathBuf;
use std::process::Command;

use common::{start_with_net, test_settings};
use rcgen::{BasicConstraints, CertificateParams, DnType, ExtendedKeyUsagePurpose, IsCa, KeyPair};
use sweep::service::NetSettings;
use sweep::service::auth::{Role, new_secret};
use sweep::service::grpc::pb;
use sweep::service::tls::TlsFiles;
use tonic::Code;
use tonic::transport::{Certificate, ClientTlsConfig, Endpoint, Identity};

struct Pki {
    dir: PathBuf,
    ca: String,
}

impl Pki {
    /// A CA, a server certificate for localhost and 127.0.0.1, and client
    /// certificates for `clients` (common names).
    fn new(tag: &str, clients: &[&str]) -> Pki {
        let dir = std::env::temp_dir().join(format!("sweep-tls-{tag}-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let ca_key = KeyPair::generate().unwrap();
        let mut ca_params = CertificateParams::new(Vec::<String>::new()).unwrap();
        ca_params.is_ca = IsCa::Ca(BasicConstraints::Unconstrained);
        ca_params.distinguished_name.push(DnType::CommonName, "sweep test CA");
        let ca = ca_params.self_signed(&ca_key).unwrap();
        let issue = |names: Vec<String>, cn: &str, usage: ExtendedKeyUsagePurpose, file: &str| {
            let key = KeyPair::generate().unwrap();
            let mut params = CertificateParams::new(names).unwrap();
            params.distinguished_name.push(DnType::CommonName, cn);
            params.extended_key_usages = vec![usage];
            let cert = params.signed_by(&key, &ca, &ca_key).unwrap();
            std::fs::write(dir.join(format!("{file}.pem")), cert.pem()).unwrap();
            std::fs::write(dir.join(format!("{file}.key")), key.serialize_pem()).unwrap();
        };
        issue(
            vec!["localhost".into(), "127.0.0.1".into()],
            "sweep server",
            ExtendedKeyUsagePurpose::ServerAuth,
            "server",
        );
        for name in clients {
            issue(Vec::new(), name, ExtendedKeyUsagePurpose::ClientAuth, name);
        }
        std::fs::write(dir.join("ca.pem"), ca.pem()).unwrap();
        Pki { ca: ca.pem(), dir }
    }

    fn files(&self, client_ca: bool) -> TlsFiles {
        TlsFiles {
            cert: self.dir.join("server.pem"),
            key: self.dir.join("server.key"),
            client_ca: client_ca.then(|| self.dir.join("ca.pem")),
        }
    }

    fn path(&self, name: &str) -> PathBuf {
        self.dir.join(name)
    }

    async fn channel(
        &self,
        grpc: &str,
        client: Option<&str>,
    ) -> Result<tonic::transport::Channel, tonic::transport::Error> {
        let mut tls = ClientTlsConfig::new().ca_certificate(Certificate::from_pem(&self.ca)).domain_name("localhost");
        if let Some(name) = client {
            let cert = std::fs::read(self.dir.join(format!("{name}.pem"))).unwrap();
            let key = std::fs::read(self.dir.join(format!("{name}.key"))).unwrap();
            tls = tls.identity(Identity::from_pem(cert, key));
        }
        let url = grpc.replace("http://", "https://");
        Endpoint::from_shared(url).unwrap().tls_config(tls).unwrap().connect().await
    }
}

fn port_of(url: &str) -> &str {
    url.rsplit(':').next().unwrap()
}

fn have(program: &str, probe: &[&str]) -> bool {
    Command::new(program).args(probe).output().is_ok_and(|o| o.status.success())
}

/// `curl` with the CA succeeds, plain HTTP to the same port does not; a
/// tonic client and a Python grpcio client trusting the CA both work.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn clients_that_trust_the_ca_connect_and_plain_http_does_not() {
    let pki = Pki::new("server", &[]);
    let net = NetSettings { tls: Some(pki.files(false)), ..Default::default() };
    let server = start_with_net("tls", test_settings(0), net).await;
    let https = server.http.replace("http://", "https://");

    if have("curl", &["--version"]) {
        let ca = pki.path("ca.pem");
        let ok = Command::new("curl")
            .args(["-sS", "--cacert", ca.to_str().unwrap()])
            .arg(format!("{https}/healthz"))
            .output()
            .unwrap();
        assert!(ok.status.success(), "{}", String::from_utf8_lossy(&ok.stderr));
        assert_eq!(String::from_utf8_lossy(&ok.stdout), "ok");
        let plain =
            Command::new("curl").args(["-sS", "-m", "5"]).arg(format!("{}/healthz", server.http)).output().unwrap();
        assert!(!plain.status.success() || plain.stdout != b"ok", "plain HTTP was served on the TLS port");
        let untrusted = Command::new("curl").args(["-sS", "-m", "5"]).arg(format!("{https}/healthz")).output().unwrap();
        assert!(!untrusted.status.success(), "a client without the CA must not trust the server");
    } else {
        println!("skipped the curl checks: curl is not installed");
    }

    let channel = pki.channel(&server.grpc, None).await.unwrap();
    let mut exp = pb::experiment_service_client::ExperimentServiceClient::new(channel);
    exp.list_experiments(pb::ListExperimentsRequest::default()).await.unwrap();

    let probe = "import grpc";
    if have("python3", &["-c", probe]) {
        let script = format!(
            "import grpc, sys\n\
             creds = grpc.ssl_channel_credentials(open({ca:?}, 'rb').read())\n\
             ch = grpc.secure_channel('localhost:{port}', creds)\n\
             check = ch.unary_unary('/grpc.health.v1.Health/Check')\n\
             reply = check(b'', timeout=10)\n\
             sys.stdout.write(reply.hex())\n",
            ca = pki.path("ca.pem").to_str().unwrap(),
            port = port_of(&server.grpc)
        );
        let out = Command::new("python3").args(["-c", &script]).output().unwrap();
        assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
        // HealthCheckResponse { status: SERVING (1) }.
        assert_eq!(String::from_utf8_lossy(&out.stdout), "0801");
    } else {
        println!("skipped the grpcio check: Python's grpcio is not installed (scripts/test installs it)");
    }
    server.stop().await;
}

/// With a client CA, every client needs a certificate; a robot's stands
/// for the robot token of the same name.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_robot_certificate_stands_for_its_token_and_no_certificate_is_refused() {
    let pki = Pki::new("mutual", &["robot-1", "stranger"]);
    let net = NetSettings { tls: Some(pki.files(true)), auth_required: true, ..Default::default() };
    let server = start_with_net("mtls", test_settings(0), net).await;
    let secret = new_secret().unwrap();
    let token = server.app.store.create_token(&secret, "robot-1", Role::Robot, &[]).await.unwrap();

    let refused = match pki.channel(&server.grpc, None).await {
        Err(_) => true,
        Ok(channel) => pb::policy_service_client::PolicyServiceClient::new(channel)
            .list_keys(pb::ListKeysRequest::default())
            .await
            .is_err(),
    };
    assert!(refused, "a client without a certificate was served");

    let robot = pki.channel(&server.grpc, Some("robot-1")).await.unwrap();
    let mut policies = pb::policy_service_client::PolicyServiceClient::new(robot.clone());
    policies.list_keys(pb::ListKeysRequest::default()).await.unwrap();
    let mut exp = pb::experiment_service_client::ExperimentServiceClient::new(robot);
    let status = exp.list_experiments(pb::ListExperimentsRequest::default()).await.unwrap_err();
    assert_eq!(status.code(), Code::PermissionDenied, "the certificate is a robot, not a viewer: {status:?}");

    let stranger = pki.channel(&server.grpc, Some("stranger")).await.unwrap();
    let status = pb::policy_service_client::PolicyServiceClient::new(stranger)
        .list_keys(pb::ListKeysRequest::default())
        .await
        .unwrap_err();
    assert_eq!(status.code(), Code::Unauthenticated, "{status:?}");
    assert!(status.message().contains("stranger"), "{}", status.message());

    // The certificate's robot is cached for a second at most: revoked, it
    // is refused soon after.
    server.app.store.revoke_token(&token.id).await.unwrap();
    let started = std::time::Instant::now();
    while policies.list_keys(pb::ListKeysRequest::default()).await.is_ok() {
        assert!(started.elapsed() < std::time::Duration::from_secs(5), "a revoked robot's certificate is still served");
        tokio::time::sleep(std::time::Duration::from_millis(100)).await;
    }
    server.stop().await;
}

#[test]
fn a_key_that_does_not_match_the_certificate_fails_at_start() {
    let pki = Pki::new("mismatch", &["other"]);
    let files = TlsFiles { cert: pki.path("server.pem"), key: pki.path("other.key"), client_ca: None };
    let err = sweep::service::tls::acceptor(&files, sweep::service::conn::Protocol::Http).err().expect("refused");
    assert!(format!("{err:#}").contains("do not make a certificate and its key"), "{err:#}");
}

/// The nodes' connection to PostgreSQL over TLS: with the server's CA and
/// `sslmode=verify-full` the store opens and works; with another CA, or
/// without TLS against a server that takes only TLS, it does not.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_store_reaches_postgres_over_verified_tls_only() {
    let pki = Pki::new("pg", &[]);
    let other = Pki::new("pg-other", &[]);
    let read = |p: &Pki, f: &str| std::fs::read_to_string(p.path(f)).unwrap();
    let server = common::postgres::start_tls_only_server(&read(&pki, "server.pem"), &read(&pki, "server.key"));
    let port = server.rsplit(':').next().unwrap().to_string();
    let ca = pki.path("ca.pem");
    let url = |db: &str, query: &str| format!("postgres://sweep@localhost:{port}/{db}?{query}");
    // The server may still be starting.
    let deadline = std::time::Instant::now() + std::time::Duration::from_secs(30);
    let verified = format!("sslmode=verify-full&sslrootcert={}", ca.display());
    let store = loop {
        match sweep::service::store::Store::open(&url("postgres", &verified)).await {
            Ok(s) => break s,
            Err(e) if std::time::Instant::now() < deadline && format!("{e:#}").contains("starting up") => {
                tokio::time::sleep(std::time::Duration::from_millis(200)).await
            }
            Err(e) => panic!("verified TLS to PostgreSQL failed: {e:#}"),
        }
    };
    let exp = sweep::engine::spec::Experiment::from_json(r#"{"map": "thesis-3x3", "runs": 1}"#).unwrap();
    let (row, _) =
        store.create_experiment(&exp, None, 0, None, sweep::service::store::Admission::default()).await.unwrap();
    assert_eq!(store.get_experiment(&row.id).await.unwrap().id, row.id);

    let wrong_ca = format!("sslmode=verify-full&sslrootcert={}", other.path("ca.pem").display());
    let refused = sweep::service::store::Store::open(&url("postgres", &wrong_ca)).await;
    assert!(refused.is_err(), "a server certificate from another CA was accepted");
    let plain = sweep::service::store::Store::open(&url("postgres", "sslmode=disable")).await;
    let why = format!("{:#}", plain.err().expect("a plain connection to a TLS-only server was accepted"));
    assert!(why.contains("no encryption") || why.contains("pg_hba"), "{why}");
}
