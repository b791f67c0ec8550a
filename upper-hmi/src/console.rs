//! The messages between upper-hmi and a browser on `/ws`, and how a browser's text is read.
//!
//! Browser → console: `{"type":"request","id":N,"op":…,"args":…}`, the §2.1
//! request shape. Console → browser: `welcome`, `telemetry`, `response`,
//! `event` (the §2.1 bodies, unchanged) and `link`.
//!
//! These two console-only shapes (`welcome` for browsers, `link`) belong in
//! `proto` by the workspace invariant; they live here until the lead adds a
//! `proto::console` module, and should move there unchanged.

use proto::hmi::{
    AssemblyInfo, ClientMessage, Command, ErrorBody, ErrorCode, Event, Request, Response, Role,
    Telemetry,
};
use serde::{Deserialize, Serialize};

use crate::auth::ConsoleRole;
use crate::requests::BrowserId;

/// What the console sends a browser.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(tag = "type", rename_all = "snake_case")]
pub enum ConsoleMessage {
    /// First message on every WebSocket.
    Welcome(ConsoleWelcome),
    /// The master's telemetry, as master-pc sent it.
    Telemetry(Telemetry),
    /// The answer to this browser's request, with the browser's own id.
    Response(Response),
    /// An event from master-pc.
    Event(Event),
    /// The master link went up or down.
    Link(LinkState),
}

/// The first message to a browser: who it is, the assembly and the link.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ConsoleWelcome {
    /// `upper-hmi` and its version.
    pub server: String,
    /// This browser's connection number, for logs.
    pub browser: BrowserId,
    /// The console user this browser is logged in as.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub user: Option<String>,
    /// That user's role: a viewer's state-changing requests are refused.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub role: Option<ConsoleRole>,
    /// The assembly master-pc runs; `null` until the link has been up once.
    pub assembly: Option<AssemblyInfo>,
    /// The master link now.
    pub link: LinkState,
}

/// The state of the link to master-pc as browsers see it.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct LinkState {
    /// Whether master-pc has welcomed us and the connection is up.
    pub connected: bool,
    /// One line a person can read: where, as what, or why not.
    pub detail: String,
    /// The role master-pc granted (an observer cannot move the arm); absent while down.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub role: Option<Role>,
    /// The assembly from master-pc's welcome, sent when the link comes up.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub assembly: Option<AssemblyInfo>,
}

/// The text a browser sees when its message cannot be read.
const SHAPE: &str = r#"send {"type":"request","id":N,"op":"…","args":{…}}"#;

/// Reads one text message from a browser: a request to forward, or the response to send back.
///
/// The request is also checked against the operation set of §2.1, so an
/// unknown op or bad arguments are answered here without a round trip.
pub fn parse_browser_text(text: &str) -> Result<Request, Response> {
    match serde_json::from_str::<ClientMessage>(text) {
        Ok(ClientMessage::Request(req)) => match Command::parse(&req) {
            Ok(_) => Ok(req),
            Err(e) => Err(Response::err(Some(req.id), e)),
        },
        Ok(ClientMessage::Hello(_)) => Err(Response::err(
            None,
            ErrorBody::new(
                ErrorCode::BadRequest,
                format!(
                    "browsers do not say hello: upper-hmi holds the link to master-pc; {SHAPE}"
                ),
            ),
        )),
        Err(e) => {
            let id = serde_json::from_str::<serde_json::Value>(text)
                .ok()
                .and_then(|v| v.get("id").and_then(serde_json::Value::as_u64));
            Err(Response::err(
                id,
                ErrorBody::new(
                    ErrorCode::BadRequest,
                    format!("malformed message: {e}; {SHAPE}"),
                ),
            ))
        }
    }
}

/// A `bad_request` for a frame that is not text.
pub fn binary_refused() -> Response {
    Response::err(
        None,
        ErrorBody::new(
            ErrorCode::BadRequest,
            format!("binary frames are not accepted; {SHAPE} as a text frame"),
        ),
    )
}

#[cfg(test)]
mod tests {
    use super::*;
    use serde_json::json;

    #[test]
    fn a_request_in_the_link_shape_is_accepted() {
        let r = parse_browser_text(
            r#"{"type":"request","id":4,"op":"move_j","args":{"target":[0,0,0,0,0,0],"speed":0.5}}"#,
        )
        .unwrap();
        assert_eq!(r.id, 4);
        assert_eq!(r.op, "move_j");
    }

    #[test]
    fn malformed_text_is_a_bad_request_with_the_id_when_found() {
        let e = parse_browser_text("{oops").unwrap_err();
        assert_eq!(e.id, None);
        assert_eq!(e.error.as_ref().unwrap().code, ErrorCode::BadRequest);
        let e = parse_browser_text(r#"{"type":"request","id":9}"#).unwrap_err();
        assert_eq!(e.id, Some(9));
        assert!(e.error.unwrap().message.contains("\"type\":\"request\""));
    }

    #[test]
    fn unknown_ops_and_bad_arguments_are_answered_locally() {
        let e =
            parse_browser_text(r#"{"type":"request","id":2,"op":"fly","args":{}}"#).unwrap_err();
        assert_eq!(e.id, Some(2));
        assert_eq!(e.error.unwrap().code, ErrorCode::UnknownOp);
        let e =
            parse_browser_text(r#"{"type":"request","id":3,"op":"move_j","args":{"target":"up"}}"#)
                .unwrap_err();
        assert_eq!(e.error.unwrap().code, ErrorCode::BadRequest);
    }

    #[test]
    fn a_browser_hello_is_refused() {
        let e = parse_browser_text(
            r#"{"type":"hello","protocol":1,"client":"x","token":"t","role":"operator"}"#,
        )
        .unwrap_err();
        assert_eq!(e.error.unwrap().code, ErrorCode::BadRequest);
    }

    #[test]
    fn link_messages_have_the_documented_shape() {
        let m = ConsoleMessage::Link(LinkState {
            connected: false,
            detail: "down".into(),
            role: None,
            assembly: None,
        });
        assert_eq!(
            serde_json::to_value(&m).unwrap(),
            json!({"type":"link","connected":false,"detail":"down"})
        );
    }
}
