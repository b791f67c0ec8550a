//! Who may do what: console roles, argon2 password hashes, session tokens, the login rate limit and the cookie.
//!
//! Everything here is synchronous and free of sockets; the HTTP handlers in
//! [`crate::api`] and [`crate::http`] call it. Hashing is slow on purpose
//! (argon2id, tens of milliseconds), so callers run it on a blocking thread.

use std::collections::{HashMap, VecDeque};
use std::net::IpAddr;
use std::sync::Mutex;
use std::time::{Duration, Instant};

use argon2::{Argon2, PasswordHasher, PasswordVerifier};
use rand::TryRngCore;
use serde::{Deserialize, Serialize};

/// The session cookie's name.
pub const COOKIE: &str = "modarm_session";
/// How long a session lasts after login.
pub const SESSION_LIFETIME: Duration = Duration::from_secs(12 * 3600);
/// Failed logins one client address may make within [`RATE_WINDOW`].
pub const RATE_LIMIT: usize = 5;
/// The window the failed logins are counted in.
pub const RATE_WINDOW: Duration = Duration::from_secs(60);
/// Shortest password the console accepts for a new or changed password.
pub const MIN_PASSWORD: usize = 8;
/// Longest password hashed (argon2 takes any length; this bounds the work a request can ask for).
pub const MAX_PASSWORD: usize = 256;

/// A console user's role.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Serialize, Deserialize, Hash)]
#[serde(rename_all = "snake_case")]
pub enum ConsoleRole {
    /// Sees everything, commands nothing.
    Viewer,
    /// Commands the arm, edits programs, uses the simulator panel.
    Operator,
    /// An operator who also manages users.
    Admin,
}

impl ConsoleRole {
    /// The role's name as stored and sent.
    pub fn as_str(self) -> &'static str {
        match self {
            ConsoleRole::Viewer => "viewer",
            ConsoleRole::Operator => "operator",
            ConsoleRole::Admin => "admin",
        }
    }

    /// Parses a stored or requested role name.
    pub fn parse(s: &str) -> Option<ConsoleRole> {
        match s {
            "viewer" => Some(ConsoleRole::Viewer),
            "operator" => Some(ConsoleRole::Operator),
            "admin" => Some(ConsoleRole::Admin),
            _ => None,
        }
    }

    /// Whether this role may command the arm and change stored state.
    pub fn can_operate(self) -> bool {
        self >= ConsoleRole::Operator
    }
}

/// The §2.1 operations a viewer may send: they read and change nothing.
pub const READ_ONLY_OPS: &[&str] = &["get_assembly", "fk", "ik", "subscribe"];

/// Whether `op` changes the arm's state (and so needs an operator).
pub fn op_changes_state(op: &str) -> bool {
    !READ_ONLY_OPS.contains(&op)
}

/// Whether a viewer may send `op`: the read-only operations, and the
/// emergency stop, which works from every station as on a real cell
/// (master-pc takes it from observers too). Releasing it needs an operator.
pub fn viewer_may_send(op: &str) -> bool {
    !op_changes_state(op) || op == "estop"
}

/// Hashes `password` with argon2id and a fresh random salt, as a PHC string.
pub fn hash_password(password: &str) -> String {
    Argon2::default()
        .hash_password(password.as_bytes())
        .expect("argon2 hashes any password up to MAX_PASSWORD bytes with a 16-byte salt")
        .to_string()
}

/// A hash of a password nobody has, verified against when the user does not
/// exist so that a wrong user name takes as long as a wrong password.
pub fn decoy_hash() -> &'static str {
    static DECOY: std::sync::OnceLock<String> = std::sync::OnceLock::new();
    DECOY.get_or_init(|| hash_password(&random_token()))
}

/// Whether `password` matches the PHC string `hash`; a malformed hash never matches.
pub fn verify_password(password: &str, hash: &str) -> bool {
    Argon2::default()
        .verify_password(password.as_bytes(), hash)
        .is_ok()
}

/// Checks a new password; `Err` says what is wrong with it.
pub fn check_password(password: &str) -> Result<(), String> {
    let n = password.chars().count();
    if n < MIN_PASSWORD {
        return Err(format!(
            "the password has {n} characters; use at least {MIN_PASSWORD}"
        ));
    }
    if password.len() > MAX_PASSWORD {
        return Err(format!(
            "the password is longer than {MAX_PASSWORD} bytes; use a shorter one"
        ));
    }
    Ok(())
}

/// Checks a user name; `Err` says what is wrong with it.
pub fn check_user_name(name: &str) -> Result<(), String> {
    let ok_len = (1..=32).contains(&name.len());
    let ok_chars = name
        .chars()
        .all(|c| c.is_ascii_alphanumeric() || matches!(c, '_' | '-' | '.'));
    if ok_len && ok_chars {
        Ok(())
    } else {
        Err(format!(
            "user name {name:?} is not valid; use 1 to 32 letters, digits, '_', '-' or '.'"
        ))
    }
}

/// 32 random bytes as hex, from the operating system's generator.
pub fn random_token() -> String {
    let mut bytes = [0u8; 32];
    rand::rngs::OsRng
        .try_fill_bytes(&mut bytes)
        .expect("the operating system's random generator works");
    bytes.iter().map(|b| format!("{b:02x}")).collect()
}

/// Who a session belongs to.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct SessionInfo {
    /// The user name.
    pub user: String,
    /// The user's role now (changed by an administrator without a new login).
    pub role: ConsoleRole,
}

/// One logged-in browser.
#[derive(Debug, Clone)]
struct Session {
    /// Whose it is.
    info: SessionInfo,
    /// When it stops being valid.
    expires: Instant,
}

/// The sessions of logged-in users, by token.
///
/// Kept in memory only: a restarted console logs everybody out, which is the
/// safe side for a machine that moves.
#[derive(Debug, Default)]
pub struct Sessions {
    /// Live sessions by token.
    by_token: Mutex<HashMap<String, Session>>,
}

impl Sessions {
    /// Opens a session for `info` at `now`; returns its token.
    pub fn open(&self, info: SessionInfo, now: Instant) -> String {
        let token = random_token();
        let mut map = lock(&self.by_token);
        // Expired sessions are dropped on each login, so the map stays small.
        map.retain(|_, s| s.expires > now);
        map.insert(
            token.clone(),
            Session {
                info,
                expires: now + SESSION_LIFETIME,
            },
        );
        token
    }

    /// The session of `token` if it is valid at `now`.
    pub fn get(&self, token: &str, now: Instant) -> Option<SessionInfo> {
        let mut map = lock(&self.by_token);
        match map.get(token) {
            Some(s) if s.expires > now => Some(s.info.clone()),
            Some(_) => {
                map.remove(token);
                None
            }
            None => None,
        }
    }

    /// Ends the session of `token`; returns whose it was.
    pub fn close(&self, token: &str) -> Option<SessionInfo> {
        lock(&self.by_token).remove(token).map(|s| s.info)
    }

    /// Gives every session of `user` the role `role` (an administrator changed it).
    pub fn set_role(&self, user: &str, role: ConsoleRole) {
        for s in lock(&self.by_token).values_mut() {
            if s.info.user == user {
                s.info.role = role;
            }
        }
    }

    /// Ends every session of `user` (deleted, or password changed).
    pub fn close_user(&self, user: &str) {
        lock(&self.by_token).retain(|_, s| s.info.user != user);
    }
}

/// Failed logins per client address, for the rate limit.
#[derive(Debug, Default)]
pub struct LoginLimiter {
    /// Times of recent failures, oldest first, by address.
    failures: Mutex<HashMap<IpAddr, VecDeque<Instant>>>,
}

impl LoginLimiter {
    /// `Err(wait)` when `addr` has used up its failures and must wait `wait` before trying again.
    pub fn check(&self, addr: IpAddr, now: Instant) -> Result<(), Duration> {
        let mut map = lock(&self.failures);
        let Some(q) = map.get_mut(&addr) else {
            return Ok(());
        };
        while q
            .front()
            .is_some_and(|t| now.duration_since(*t) >= RATE_WINDOW)
        {
            q.pop_front();
        }
        if q.is_empty() {
            map.remove(&addr);
            return Ok(());
        }
        if q.len() >= RATE_LIMIT {
            let oldest = *q.front().expect("not empty");
            return Err(RATE_WINDOW.saturating_sub(now.duration_since(oldest)));
        }
        Ok(())
    }

    /// Records a failed login from `addr`.
    pub fn fail(&self, addr: IpAddr, now: Instant) {
        let mut map = lock(&self.failures);
        // Many addresses failing once each must not grow the map without bound.
        if map.len() >= 4096 {
            map.retain(|_, q| {
                q.back()
                    .is_some_and(|t| now.duration_since(*t) < RATE_WINDOW)
            });
        }
        let q = map.entry(addr).or_default();
        q.push_back(now);
        while q.len() > RATE_LIMIT {
            q.pop_front();
        }
    }

    /// Forgets the failures of `addr` (it logged in).
    pub fn succeed(&self, addr: IpAddr) {
        lock(&self.failures).remove(&addr);
    }
}

/// The session token in a `Cookie` header, if any.
pub fn token_from_cookies(header: &str) -> Option<&str> {
    header
        .split(';')
        .filter_map(|kv| kv.trim().split_once('='))
        .find(|(k, _)| *k == COOKIE)
        .map(|(_, v)| v.trim())
        .filter(|v| !v.is_empty())
}

/// The `Set-Cookie` value that gives a browser its session.
pub fn set_cookie(token: &str) -> String {
    format!(
        "{COOKIE}={token}; HttpOnly; SameSite=Strict; Path=/; Max-Age={}",
        SESSION_LIFETIME.as_secs()
    )
}

/// The `Set-Cookie` value that deletes the session cookie.
pub fn clear_cookie() -> String {
    format!("{COOKIE}=; HttpOnly; SameSite=Strict; Path=/; Max-Age=0")
}

fn lock<T>(m: &Mutex<T>) -> std::sync::MutexGuard<'_, T> {
    m.lock().unwrap_or_else(|poisoned| poisoned.into_inner())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_hash_verifies_its_password_only() {
        let h = hash_password("correct horse");
        assert!(h.starts_with("$argon2id$"), "{h}");
        assert!(verify_password("correct horse", &h));
        assert!(!verify_password("correct horsf", &h));
        assert!(!verify_password("correct horse", "not a hash"));
        // Two hashes of one password differ by their salt.
        assert_ne!(h, hash_password("correct horse"));
    }

    #[test]
    fn roles_are_ordered_and_named() {
        assert!(ConsoleRole::Admin.can_operate());
        assert!(ConsoleRole::Operator.can_operate());
        assert!(!ConsoleRole::Viewer.can_operate());
        for r in [
            ConsoleRole::Viewer,
            ConsoleRole::Operator,
            ConsoleRole::Admin,
        ] {
            assert_eq!(ConsoleRole::parse(r.as_str()), Some(r));
        }
        assert_eq!(ConsoleRole::parse("root"), None);
        assert!(!op_changes_state("fk"));
        assert!(op_changes_state("move_j"));
        assert!(op_changes_state("estop"));
        assert!(viewer_may_send("estop") && viewer_may_send("ik"));
        assert!(!viewer_may_send("estop_release") && !viewer_may_send("move_j"));
    }

    #[test]
    fn sessions_expire_and_close() {
        let s = Sessions::default();
        let t0 = Instant::now();
        let info = SessionInfo {
            user: "ann".into(),
            role: ConsoleRole::Operator,
        };
        let tok = s.open(info.clone(), t0);
        assert_eq!(tok.len(), 64);
        assert_eq!(s.get(&tok, t0), Some(info.clone()));
        assert_eq!(s.get(&tok, t0 + SESSION_LIFETIME), None);
        let tok = s.open(info.clone(), t0);
        s.set_role("ann", ConsoleRole::Viewer);
        assert_eq!(s.get(&tok, t0).unwrap().role, ConsoleRole::Viewer);
        s.close_user("ann");
        assert_eq!(s.get(&tok, t0), None);
        let tok = s.open(info, t0);
        assert_eq!(s.close(&tok).unwrap().user, "ann");
        assert_eq!(s.get(&tok, t0), None);
    }

    #[test]
    fn the_limiter_allows_five_failures_a_minute_per_address() {
        let l = LoginLimiter::default();
        let a: IpAddr = "10.0.0.1".parse().unwrap();
        let b: IpAddr = "10.0.0.2".parse().unwrap();
        let t0 = Instant::now();
        for i in 0..RATE_LIMIT {
            assert!(l.check(a, t0).is_ok(), "failure {i} allowed");
            l.fail(a, t0 + Duration::from_secs(i as u64));
        }
        let wait = l.check(a, t0 + Duration::from_secs(10)).unwrap_err();
        assert_eq!(wait, Duration::from_secs(50));
        assert!(l.check(b, t0).is_ok(), "another address is not affected");
        // Once the oldest failure is a minute old, one more try is allowed.
        assert!(l.check(a, t0 + RATE_WINDOW).is_ok());
        l.succeed(a);
        assert!(l.check(a, t0 + Duration::from_secs(11)).is_ok());
    }

    #[test]
    fn the_cookie_is_found_among_others_and_set_safely() {
        assert_eq!(
            token_from_cookies("a=1; modarm_session=abc; b=2"),
            Some("abc")
        );
        assert_eq!(token_from_cookies("modarm_session="), None);
        assert_eq!(token_from_cookies("other=abc"), None);
        let c = set_cookie("abc");
        for part in [
            "modarm_session=abc",
            "HttpOnly",
            "SameSite=Strict",
            "Path=/",
            "Max-Age=",
        ] {
            assert!(c.contains(part), "{c}");
        }
        assert!(clear_cookie().contains("Max-Age=0"));
    }

    #[test]
    fn names_and_passwords_are_checked() {
        assert!(check_user_name("ann.o-1_x").is_ok());
        assert!(check_user_name("").is_err());
        assert!(check_user_name("a b").is_err());
        assert!(check_password("short").unwrap_err().contains("at least 8"));
        assert!(check_password("long enough").is_ok());
    }
}
