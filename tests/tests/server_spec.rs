//! The real `abp-server` with the oracle package: the spec it serves, health, reflection, and the
//! start-up failures that must be one clear line.

#![allow(clippy::unwrap_used, clippy::expect_used)] // a failed test should fail loudly

use abp_proto::domain::PolicySpec;
use abp_proto::v1;
use abp_tests::{ServerProcess, oracle_model_dir, run_to_exit};
use tonic_health::pb::HealthCheckRequest;
use tonic_health::pb::health_check_response::ServingStatus;
use tonic_reflection::pb::v1::ServerReflectionRequest;
use tonic_reflection::pb::v1::server_reflection_client::ServerReflectionClient;
use tonic_reflection::pb::v1::server_reflection_request::MessageRequest;
use tonic_reflection::pb::v1::server_reflection_response::MessageResponse;

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn spec_is_the_oracle_package() {
    let server = ServerProcess::start(&oracle_model_dir(), &[])
        .await
        .unwrap();
    let mut client = server.client().await.unwrap();
    let wire = client
        .get_policy_spec(v1::GetPolicySpecRequest {})
        .await
        .unwrap()
        .into_inner();
    let spec = PolicySpec::try_from(wire.clone()).unwrap();
    assert_eq!(
        (spec.model_name.as_str(), spec.model_version.as_str()),
        ("oracle", "1.0.0")
    );
    assert_eq!(
        spec.action_names,
        [
            "joint_1", "joint_2", "joint_3", "joint_4", "joint_5", "joint_6", "gripper"
        ]
    );
    let s = &spec.spline;
    assert_eq!(
        (
            s.degree,
            s.num_control_points,
            s.history_steps,
            s.horizon_steps
        ),
        (3, 8, 8, 32)
    );
    assert_eq!(
        s.knots,
        vec![
            0.0, 0.0, 0.0, 0.0, 7.8, 15.6, 23.4, 31.2, 39.0, 39.0, 39.0, 39.0
        ]
    );
    assert_eq!(spec.control_rate_hz, 30.0);
    let o = &spec.observation;
    assert_eq!((o.state_dim, o.state_history, o.cameras.len()), (7, 8, 0));
    assert_eq!(o.extras.len(), 1);
    assert_eq!(
        (o.extras[0].name.as_str(), o.extras[0].shape.as_slice()),
        ("goal", &[7usize][..])
    );
    assert_eq!(spec.refit_dims, vec![0, 1, 2, 3, 4, 5]);
    assert_eq!(spec.default_steps, 10);
    assert_eq!((spec.ccr.n_free, spec.ccr.last_point_weight), (4, 0.05));
    assert_eq!(
        (spec.action_min, spec.action_max),
        (vec![-2.0; 7], vec![2.0; 7])
    );
    assert_eq!(spec.max_request_bytes, 16 * 1024 * 1024);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn steps_flag_sets_the_default_steps() {
    let server = ServerProcess::start(&oracle_model_dir(), &["--steps", "3"])
        .await
        .unwrap();
    let mut client = server.client().await.unwrap();
    let spec = client
        .get_policy_spec(v1::GetPolicySpecRequest {})
        .await
        .unwrap()
        .into_inner();
    assert_eq!(spec.default_steps, 3);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn health_reports_serving_for_the_server_and_the_service() {
    let server = ServerProcess::start(&oracle_model_dir(), &[])
        .await
        .unwrap();
    let mut health = server.health_client().await.unwrap();
    for service in ["", "abpolicy.v1.PolicyService"] {
        let resp = health
            .check(HealthCheckRequest {
                service: service.into(),
            })
            .await
            .unwrap()
            .into_inner();
        assert_eq!(
            resp.status,
            ServingStatus::Serving as i32,
            "service `{service}`"
        );
    }
    let unknown = health
        .check(HealthCheckRequest {
            service: "no.such.Service".into(),
        })
        .await
        .unwrap_err();
    assert_eq!(unknown.code(), tonic::Code::NotFound);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn reflection_lists_the_policy_and_health_services() {
    let server = ServerProcess::start(&oracle_model_dir(), &[])
        .await
        .unwrap();
    let channel = tonic::transport::Channel::from_shared(server.url())
        .unwrap()
        .connect()
        .await
        .unwrap();
    let mut reflection = ServerReflectionClient::new(channel);
    let request = ServerReflectionRequest {
        host: String::new(),
        message_request: Some(MessageRequest::ListServices(String::new())),
    };
    let mut answers = reflection
        .server_reflection_info(tokio_stream::iter([request]))
        .await
        .unwrap()
        .into_inner();
    let answer = answers.message().await.unwrap().expect("one answer");
    let Some(MessageResponse::ListServicesResponse(list)) = answer.message_response else {
        panic!("expected a service list, got {:?}", answer.message_response);
    };
    let mut names: Vec<String> = list.service.into_iter().map(|s| s.name).collect();
    names.sort();
    assert_eq!(
        names,
        [
            "abpolicy.v1.PolicyService",
            "grpc.health.v1.Health",
            "grpc.reflection.v1.ServerReflection"
        ]
    );
}

#[test]
fn cuda_on_the_cpu_only_library_refuses_to_start() {
    let model = oracle_model_dir();
    let out = run_to_exit(
        &[
            "--model",
            model.to_str().unwrap(),
            "--device",
            "cuda",
            "--listen",
            "127.0.0.1:0",
            "--metrics",
            "127.0.0.1:0",
        ],
        &[],
    )
    .unwrap();
    assert_eq!(out.status.code(), Some(1), "{out:?}");
    assert_eq!(
        out.error_line(),
        "abp-server: error: CUDA execution provider could not be registered (CUDA execution provider is not \
         enabled in this build.); refusing to fall back to the CPU"
    );
    assert!(!out.stdout.contains("listening"), "{out:?}");
}

#[test]
fn a_missing_onnx_runtime_is_one_line_that_says_make_ort() {
    let model = oracle_model_dir();
    let out = run_to_exit(
        &[
            "--model",
            model.to_str().unwrap(),
            "--ort-lib",
            "/nonexistent/libonnxruntime.so",
        ],
        &[],
    )
    .unwrap();
    assert_eq!(out.status.code(), Some(1));
    assert_eq!(out.stderr.lines().count(), 1, "{out:?}");
    let line = out.error_line();
    assert!(
        line.starts_with(
            "abp-server: error: ONNX Runtime library not found at /nonexistent/libonnxruntime.so"
        ),
        "{line}"
    );
    assert!(line.contains("run `make ort`"), "{line}");
}

#[test]
fn a_package_whose_graphs_disagree_with_policy_json_is_refused() {
    let dir = tempfile::tempdir().unwrap();
    for f in ["policy.json", "encoder.onnx", "velocity.onnx"] {
        std::fs::copy(oracle_model_dir().join(f), dir.path().join(f)).unwrap();
    }
    // Declare an 8-dim state: the encoder graph takes 7.
    let policy = std::fs::read_to_string(dir.path().join("policy.json")).unwrap();
    let policy = policy
        .replace("\"state_dim\": 7", "\"state_dim\": 8")
        .replace(
            "\"state_min\": [\n      -2.0,",
            "\"state_min\": [\n      -2.0,\n      -2.0,",
        );
    let policy = policy.replace(
        "\"state_max\": [\n      2.0,",
        "\"state_max\": [\n      2.0,\n      2.0,",
    );
    std::fs::write(dir.path().join("policy.json"), policy).unwrap();
    let out = run_to_exit(&["--model", dir.path().to_str().unwrap()], &[]).unwrap();
    assert_eq!(out.status.code(), Some(1));
    let line = out.error_line();
    assert!(line.contains("encoder.onnx does not match policy.json: input `state` has shape [-1, 8, 7], expected [batch, 8, 8]"), "{line}");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_config_file_applies_and_flags_win_over_it() {
    let dir = tempfile::tempdir().unwrap();
    let config = dir.path().join("server.toml");
    std::fs::write(&config, "steps = 4\nmax_request_bytes = 65536\n").unwrap();
    let config = config.to_str().unwrap();
    for (extra, want_steps) in [(vec![], 4), (vec!["--steps", "3"], 3)] {
        let mut args = vec!["--config", config];
        args.extend(extra);
        let server = ServerProcess::start(&oracle_model_dir(), &args)
            .await
            .unwrap();
        let mut client = server.client().await.unwrap();
        let spec = client
            .get_policy_spec(v1::GetPolicySpecRequest {})
            .await
            .unwrap()
            .into_inner();
        assert_eq!(
            (spec.default_steps, spec.max_request_bytes),
            (want_steps, 65536)
        );
    }
}
