//! The dashboard's HTTP API on a real socket: the token (when one is set) on
//! every route but the page, the other-origin refusal, the operator requests
//! and their errors, and the snapshot's shape.

use std::time::Duration;

use ground_station::dashboard::{Dashboard, DashboardConfig};
use ground_station::live::LiveRovers;

const TOKEN: &str = "s3cret-token-0123456789";

fn status(r: Result<ureq::Response, ureq::Error>) -> u16 {
    match r {
        Ok(r) => r.status(),
        Err(ureq::Error::Status(code, _)) => code,
        Err(e) => panic!("{e}"),
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_token_guards_every_route_and_requests_are_checked() {
    let live = LiveRovers::new("st");
    let rover = live.connect("r1", "cam", None);
    let cfg = DashboardConfig { listen: "127.0.0.1:0".parse().unwrap(), ..Default::default() };
    let d = Dashboard::start(&cfg, Some(TOKEN.into()), live.clone()).await.unwrap();
    let base = format!("http://{}", d.local_addr());
    let checks = tokio::task::spawn_blocking(move || {
        let bearer = format!("Bearer {TOKEN}");
        // The page itself holds no data: served to anyone (it asks for the token in its URL).
        assert_eq!(status(ureq::get(&format!("{base}/")).call()), 200);
        for path in ["/api/snapshot", "/metrics", "/ws"] {
            assert_eq!(status(ureq::get(&format!("{base}{path}")).call()), 401, "{path} without a token");
            assert_eq!(status(ureq::get(&format!("{base}{path}")).set("Authorization", "Bearer wrong-token-000000000").call()), 401, "{path} with a wrong token");
        }
        assert_eq!(status(ureq::get(&format!("{base}/api/snapshot?token={TOKEN}")).call()), 200, "?token= (the page's websocket way)");
        let snap: serde_json::Value = ureq::get(&format!("{base}/api/snapshot")).set("Authorization", &bearer).call().unwrap().into_json().unwrap();
        assert_eq!(snap["station_id"], "st");
        assert_eq!(snap["rovers"][0]["id"], "r1");
        assert_eq!(snap["rovers"][0]["connected"], true);
        assert_eq!(snap["rovers"][0]["link"]["latency_hist"]["counts"].as_array().unwrap().len(), 12);
        let post = |path: &str, body: &str, auth: bool, origin: Option<&str>| {
            let mut r = ureq::post(&format!("{base}{path}"));
            if auth {
                r = r.set("Authorization", &bearer);
            }
            if let Some(o) = origin {
                r = r.set("Origin", o);
            }
            status(r.send_string(body))
        };
        assert_eq!(post("/api/rovers/r1/stop", "", false, None), 401);
        assert_eq!(post("/api/rovers/r1/stop", "", true, Some("http://evil.example")), 403, "another origin's page");
        assert_eq!(post("/api/rovers/nobody/stop", "", true, None), 404);
        for bad in ["not json", r#"{"x": 1}"#, r#"{"x": 1, "y": 2, "clear": true}"#, r#"{"x": 1, "y": 2, "z": 3}"#, r#"{"x": 1e40, "y": 0}"#] {
            assert_eq!(post("/api/rovers/r1/goal", bad, true, None), 400, "goal {bad}");
        }
        // The dashboard's own origin is fine.
        let host = base.trim_start_matches("http://").to_string();
        assert_eq!(post("/api/rovers/r1/stop", "", true, Some(&format!("http://{host}"))), 200);
        assert_eq!(post("/api/rovers/r1/goal", r#"{"x": 3, "y": -1}"#, true, None), 200);
        let snap: serde_json::Value = ureq::get(&format!("{base}/api/snapshot")).set("Authorization", &bearer).call().unwrap().into_json().unwrap();
        assert_eq!(snap["rovers"][0]["operator_stop"], true);
        assert_eq!(snap["rovers"][0]["goal"], serde_json::json!([3.0, -1.0]));
        assert_eq!(post("/api/rovers/r1/goal", r#"{"clear": true}"#, true, None), 200);
        assert_eq!(post("/api/rovers/r1/resume", "", true, None), 200);
    });
    tokio::time::timeout(Duration::from_secs(30), checks).await.unwrap().unwrap();
    let op = *rover.operator.borrow();
    assert!(!op.stop);
    assert_eq!(op.goal, Some(ground_station::live::GoalRequest::Cleared));
    d.shutdown().await;
}
