//! The console's records in SQLite: users, the audit log and programs, in `--data-dir`/console.sqlite3.
//!
//! One connection behind a mutex; every statement is short. The audit log is
//! appended from the relay's hot path through [`AuditLog`], whose writer
//! thread owns the disk I/O, so no browser and no master line waits on SQLite.

use std::path::{Path, PathBuf};
use std::sync::{Arc, Mutex, MutexGuard};

use rusqlite::{params, Connection, OptionalExtension};
use serde::Serialize;
use serde_json::Value;

use crate::auth::ConsoleRole;

/// The database file's name inside the data directory.
pub const FILE: &str = "console.sqlite3";

/// Why a stored record could not be read or changed.
#[derive(Debug, thiserror::Error)]
pub enum StoreError {
    /// The data directory or the database could not be opened.
    #[error("cannot open the console's database {path}: {message}; check --data-dir / MODARM_HMI_DATA is a writable directory")]
    Open {
        /// The database file.
        path: PathBuf,
        /// What failed.
        message: String,
    },
    /// SQLite failed on a statement.
    #[error("the console's database failed: {0}; see upper-hmi's log")]
    Sql(#[from] rusqlite::Error),
    /// No such user.
    #[error("there is no user {0:?}")]
    NoUser(String),
    /// The user exists already.
    #[error("user {0:?} exists already; change it with PUT /api/users/{0}")]
    UserExists(String),
    /// The change would leave no administrator.
    #[error("{0:?} is the last administrator; make another user admin first")]
    LastAdmin(String),
    /// No such program.
    #[error("there is no program {0:?}")]
    NoProgram(String),
}

/// A user as listed (never with the hash).
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct UserInfo {
    /// The user name.
    pub user: String,
    /// The role.
    pub role: ConsoleRole,
    /// Created, Unix time in seconds.
    pub created: f64,
    /// Last changed, Unix time in seconds.
    pub updated: f64,
}

/// A user with the password hash, for login.
#[derive(Debug, Clone)]
pub struct Credentials {
    /// The user name.
    pub user: String,
    /// The role.
    pub role: ConsoleRole,
    /// The argon2 PHC string.
    pub password_hash: String,
}

/// One line of the audit log.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct AuditEntry {
    /// Row id, increasing; absent before the row is written.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub id: Option<i64>,
    /// When it happened (for a command: when the browser sent it), Unix time in seconds.
    pub time: f64,
    /// Who did it; `None` for an unknown user name at login.
    pub user: Option<String>,
    /// `command`, `login`, `login_failed`, `logout`, `user_created`, `user_changed`, `user_deleted`,
    /// `program_saved`, `program_deleted` or `sim`.
    pub kind: String,
    /// The operation (a command's op, a sim call's path), when there is one.
    pub op: Option<String>,
    /// The arguments as sent, when there are any.
    pub args: Option<Value>,
    /// `ok`, or the error code and message.
    pub outcome: String,
    /// Whether it succeeded.
    pub ok: bool,
}

/// A stored program's summary.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct ProgramSummary {
    /// Its name.
    pub name: String,
    /// Last saved, Unix time in seconds.
    pub updated: f64,
    /// Who saved it last.
    pub updated_by: Option<String>,
    /// How many waypoints it has.
    pub waypoint_count: usize,
}

/// The database.
#[derive(Debug, Clone)]
pub struct Store {
    /// The one connection; statements are short, so a mutex is enough.
    conn: Arc<Mutex<Connection>>,
    /// The database file, for messages.
    path: PathBuf,
}

const SCHEMA: &str = "
CREATE TABLE IF NOT EXISTS users(
    name TEXT PRIMARY KEY,
    role TEXT NOT NULL CHECK (role IN ('admin', 'operator', 'viewer')),
    password_hash TEXT NOT NULL,
    created_ms INTEGER NOT NULL,
    updated_ms INTEGER NOT NULL
);
CREATE TABLE IF NOT EXISTS audit(
    id INTEGER PRIMARY KEY AUTOINCREMENT,
    time_ms INTEGER NOT NULL,
    user TEXT,
    kind TEXT NOT NULL,
    op TEXT,
    args TEXT,
    outcome TEXT NOT NULL,
    ok INTEGER NOT NULL
);
CREATE TABLE IF NOT EXISTS programs(
    name TEXT PRIMARY KEY,
    waypoints TEXT NOT NULL,
    waypoint_count INTEGER NOT NULL,
    updated_ms INTEGER NOT NULL,
    updated_by TEXT
);
";

/// Now as Unix milliseconds.
pub fn now_ms() -> i64 {
    std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map(|d| d.as_millis() as i64)
        .unwrap_or(0)
}

fn secs(ms: i64) -> f64 {
    ms as f64 / 1000.0
}

impl Store {
    /// Opens (creating when needed) the database in `dir`.
    pub fn open(dir: &Path) -> Result<Store, StoreError> {
        let path = dir.join(FILE);
        let fail = |message: String| StoreError::Open {
            path: path.clone(),
            message,
        };
        std::fs::create_dir_all(dir).map_err(|e| fail(e.to_string()))?;
        let conn = Connection::open(&path).map_err(|e| fail(e.to_string()))?;
        // WAL with synchronous=NORMAL: a commit does not wait for fsync, and a
        // crash loses at most the last commits, never the database.
        conn.pragma_update(None, "journal_mode", "WAL")
            .map_err(|e| fail(e.to_string()))?;
        conn.pragma_update(None, "synchronous", "NORMAL")
            .map_err(|e| fail(e.to_string()))?;
        conn.busy_timeout(std::time::Duration::from_secs(5))
            .map_err(|e| fail(e.to_string()))?;
        conn.execute_batch(SCHEMA)
            .map_err(|e| fail(e.to_string()))?;
        Ok(Store {
            conn: Arc::new(Mutex::new(conn)),
            path,
        })
    }

    /// The database file.
    pub fn path(&self) -> &Path {
        &self.path
    }

    fn conn(&self) -> MutexGuard<'_, Connection> {
        self.conn.lock().unwrap_or_else(|p| p.into_inner())
    }

    /// How many administrators there are.
    pub fn admin_count(&self) -> Result<usize, StoreError> {
        let n: i64 =
            self.conn()
                .query_row("SELECT COUNT(*) FROM users WHERE role = 'admin'", [], |r| {
                    r.get(0)
                })?;
        Ok(n as usize)
    }

    /// A user's credentials, for login.
    pub fn credentials(&self, user: &str) -> Result<Option<Credentials>, StoreError> {
        Ok(self
            .conn()
            .query_row(
                "SELECT name, role, password_hash FROM users WHERE name = ?1",
                [user],
                |r| {
                    Ok(Credentials {
                        user: r.get(0)?,
                        role: role_of(&r.get::<_, String>(1)?),
                        password_hash: r.get(2)?,
                    })
                },
            )
            .optional()?)
    }

    /// Every user, by name.
    pub fn users(&self) -> Result<Vec<UserInfo>, StoreError> {
        let conn = self.conn();
        let mut st =
            conn.prepare("SELECT name, role, created_ms, updated_ms FROM users ORDER BY name")?;
        let rows = st.query_map([], |r| {
            Ok(UserInfo {
                user: r.get(0)?,
                role: role_of(&r.get::<_, String>(1)?),
                created: secs(r.get(2)?),
                updated: secs(r.get(3)?),
            })
        })?;
        Ok(rows.collect::<Result<_, _>>()?)
    }

    /// Adds a user with an already hashed password.
    pub fn create_user(
        &self,
        user: &str,
        role: ConsoleRole,
        password_hash: &str,
    ) -> Result<UserInfo, StoreError> {
        let now = now_ms();
        let inserted = self.conn().execute(
            "INSERT INTO users(name, role, password_hash, created_ms, updated_ms)
             VALUES (?1, ?2, ?3, ?4, ?4) ON CONFLICT(name) DO NOTHING",
            params![user, role.as_str(), password_hash, now],
        )?;
        if inserted == 0 {
            return Err(StoreError::UserExists(user.to_string()));
        }
        Ok(UserInfo {
            user: user.to_string(),
            role,
            created: secs(now),
            updated: secs(now),
        })
    }

    /// Changes a user's role and/or password hash; refuses to demote the last administrator.
    pub fn update_user(
        &self,
        user: &str,
        role: Option<ConsoleRole>,
        password_hash: Option<&str>,
    ) -> Result<UserInfo, StoreError> {
        let mut conn = self.conn();
        let tx = conn.transaction()?;
        let current: Option<(String, i64)> = tx
            .query_row(
                "SELECT role, created_ms FROM users WHERE name = ?1",
                [user],
                |r| Ok((r.get(0)?, r.get(1)?)),
            )
            .optional()?;
        let Some((current, created)) = current else {
            return Err(StoreError::NoUser(user.to_string()));
        };
        let current = role_of(&current);
        let role = role.unwrap_or(current);
        if current == ConsoleRole::Admin && role != ConsoleRole::Admin {
            let admins: i64 =
                tx.query_row("SELECT COUNT(*) FROM users WHERE role = 'admin'", [], |r| {
                    r.get(0)
                })?;
            if admins <= 1 {
                return Err(StoreError::LastAdmin(user.to_string()));
            }
        }
        let now = now_ms();
        tx.execute(
            "UPDATE users SET role = ?2, updated_ms = ?3 WHERE name = ?1",
            params![user, role.as_str(), now],
        )?;
        if let Some(h) = password_hash {
            tx.execute(
                "UPDATE users SET password_hash = ?2 WHERE name = ?1",
                params![user, h],
            )?;
        }
        tx.commit()?;
        Ok(UserInfo {
            user: user.to_string(),
            role,
            created: secs(created),
            updated: secs(now),
        })
    }

    /// Deletes a user; never the last administrator.
    pub fn delete_user(&self, user: &str) -> Result<(), StoreError> {
        let mut conn = self.conn();
        let tx = conn.transaction()?;
        let role: Option<String> = tx
            .query_row("SELECT role FROM users WHERE name = ?1", [user], |r| {
                r.get(0)
            })
            .optional()?;
        let Some(role) = role else {
            return Err(StoreError::NoUser(user.to_string()));
        };
        if role_of(&role) == ConsoleRole::Admin {
            let admins: i64 =
                tx.query_row("SELECT COUNT(*) FROM users WHERE role = 'admin'", [], |r| {
                    r.get(0)
                })?;
            if admins <= 1 {
                return Err(StoreError::LastAdmin(user.to_string()));
            }
        }
        tx.execute("DELETE FROM users WHERE name = ?1", [user])?;
        tx.commit()?;
        Ok(())
    }

    /// Appends one audit entry now (the [`AuditLog`] thread calls this).
    pub fn append_audit(&self, e: &AuditEntry) -> Result<(), StoreError> {
        self.conn().execute(
            "INSERT INTO audit(time_ms, user, kind, op, args, outcome, ok) VALUES (?1, ?2, ?3, ?4, ?5, ?6, ?7)",
            params![
                (e.time * 1000.0).round() as i64,
                e.user,
                e.kind,
                e.op,
                e.args.as_ref().map(Value::to_string),
                e.outcome,
                e.ok
            ],
        )?;
        Ok(())
    }

    /// The newest `limit` audit entries, newest first.
    pub fn audit(&self, limit: usize) -> Result<Vec<AuditEntry>, StoreError> {
        let conn = self.conn();
        let mut st = conn.prepare(
            "SELECT id, time_ms, user, kind, op, args, outcome, ok FROM audit ORDER BY id DESC LIMIT ?1",
        )?;
        let rows = st.query_map([limit as i64], |r| {
            let args: Option<String> = r.get(5)?;
            Ok(AuditEntry {
                id: Some(r.get(0)?),
                time: secs(r.get(1)?),
                user: r.get(2)?,
                kind: r.get(3)?,
                op: r.get(4)?,
                args: args.and_then(|a| serde_json::from_str(&a).ok()),
                outcome: r.get(6)?,
                ok: r.get(7)?,
            })
        })?;
        Ok(rows.collect::<Result<_, _>>()?)
    }

    /// Every program's summary, by name.
    pub fn programs(&self) -> Result<Vec<ProgramSummary>, StoreError> {
        let conn = self.conn();
        let mut st = conn.prepare(
            "SELECT name, updated_ms, updated_by, waypoint_count FROM programs ORDER BY name",
        )?;
        let rows = st.query_map([], |r| {
            Ok(ProgramSummary {
                name: r.get(0)?,
                updated: secs(r.get(1)?),
                updated_by: r.get(2)?,
                waypoint_count: r.get::<_, i64>(3)? as usize,
            })
        })?;
        Ok(rows.collect::<Result<_, _>>()?)
    }

    /// One program: its summary and waypoints (as JSON).
    pub fn program(&self, name: &str) -> Result<(ProgramSummary, Value), StoreError> {
        self.conn()
            .query_row(
                "SELECT name, updated_ms, updated_by, waypoint_count, waypoints FROM programs WHERE name = ?1",
                [name],
                |r| {
                    let text: String = r.get(4)?;
                    Ok((
                        ProgramSummary {
                            name: r.get(0)?,
                            updated: secs(r.get(1)?),
                            updated_by: r.get(2)?,
                            waypoint_count: r.get::<_, i64>(3)? as usize,
                        },
                        serde_json::from_str(&text).unwrap_or(Value::Null),
                    ))
                },
            )
            .optional()?
            .ok_or_else(|| StoreError::NoProgram(name.to_string()))
    }

    /// Saves (creates or replaces) a program; returns whether it existed before.
    pub fn put_program(
        &self,
        name: &str,
        waypoints: &Value,
        count: usize,
        by: &str,
    ) -> Result<(ProgramSummary, bool), StoreError> {
        let now = now_ms();
        let mut conn = self.conn();
        let tx = conn.transaction()?;
        let existed: bool = tx
            .query_row("SELECT 1 FROM programs WHERE name = ?1", [name], |_| Ok(()))
            .optional()?
            .is_some();
        tx.execute(
            "INSERT INTO programs(name, waypoints, waypoint_count, updated_ms, updated_by)
             VALUES (?1, ?2, ?3, ?4, ?5)
             ON CONFLICT(name) DO UPDATE SET waypoints = ?2, waypoint_count = ?3, updated_ms = ?4, updated_by = ?5",
            params![name, waypoints.to_string(), count as i64, now, by],
        )?;
        tx.commit()?;
        Ok((
            ProgramSummary {
                name: name.to_string(),
                updated: secs(now),
                updated_by: Some(by.to_string()),
                waypoint_count: count,
            },
            existed,
        ))
    }

    /// Deletes a program.
    pub fn delete_program(&self, name: &str) -> Result<(), StoreError> {
        let n = self
            .conn()
            .execute("DELETE FROM programs WHERE name = ?1", [name])?;
        if n == 0 {
            return Err(StoreError::NoProgram(name.to_string()));
        }
        Ok(())
    }
}

/// A stored role; the table's CHECK constraint admits only the three names.
fn role_of(s: &str) -> ConsoleRole {
    ConsoleRole::parse(s).unwrap_or(ConsoleRole::Viewer)
}

/// Appends audit entries on a thread of its own, so the relay never waits on the disk.
#[derive(Debug, Clone)]
pub struct AuditLog {
    /// Entries on their way to the writer thread.
    tx: std::sync::mpsc::Sender<AuditEntry>,
}

impl AuditLog {
    /// Starts the writer thread for `store`; it ends when every `AuditLog` clone is dropped.
    pub fn start(store: Store) -> AuditLog {
        let (tx, rx) = std::sync::mpsc::channel::<AuditEntry>();
        std::thread::Builder::new()
            .name("hmi-audit".into())
            .spawn(move || {
                for e in rx {
                    if let Err(err) = store.append_audit(&e) {
                        tracing::error!(kind = %e.kind, op = ?e.op, "audit entry not stored: {err}");
                    }
                }
            })
            .expect("the audit thread starts");
        AuditLog { tx }
    }

    /// Queues `entry` for the log.
    pub fn record(&self, entry: AuditEntry) {
        if self.tx.send(entry).is_err() {
            tracing::error!("the audit writer has stopped; an audit entry was lost");
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn temp_store() -> (Store, PathBuf) {
        let dir = std::env::temp_dir().join(format!(
            "modarm-store-test-{}-{}",
            std::process::id(),
            crate::auth::random_token()
        ));
        (Store::open(&dir).unwrap(), dir)
    }

    #[test]
    fn users_are_created_changed_and_the_last_admin_is_kept() {
        let (s, dir) = temp_store();
        s.create_user("root", ConsoleRole::Admin, "h1").unwrap();
        assert!(matches!(
            s.create_user("root", ConsoleRole::Viewer, "h"),
            Err(StoreError::UserExists(_))
        ));
        s.create_user("ann", ConsoleRole::Operator, "h2").unwrap();
        assert_eq!(s.admin_count().unwrap(), 1);
        assert!(matches!(
            s.update_user("root", Some(ConsoleRole::Viewer), None),
            Err(StoreError::LastAdmin(_))
        ));
        assert!(matches!(
            s.delete_user("root"),
            Err(StoreError::LastAdmin(_))
        ));
        s.update_user("ann", Some(ConsoleRole::Admin), Some("h3"))
            .unwrap();
        assert_eq!(s.credentials("ann").unwrap().unwrap().password_hash, "h3");
        s.delete_user("root").unwrap();
        assert!(s.credentials("root").unwrap().is_none());
        assert!(matches!(s.delete_user("root"), Err(StoreError::NoUser(_))));
        let names: Vec<String> = s.users().unwrap().into_iter().map(|u| u.user).collect();
        assert_eq!(names, vec!["ann"]);
        // Reopening the file finds what was stored.
        drop(s);
        let again = Store::open(&dir).unwrap();
        assert_eq!(again.admin_count().unwrap(), 1);
        let _ = std::fs::remove_dir_all(dir);
    }

    #[test]
    fn audit_entries_come_back_newest_first() {
        let (s, dir) = temp_store();
        for i in 0..3 {
            s.append_audit(&AuditEntry {
                id: None,
                time: 1.5 + f64::from(i),
                user: Some("ann".into()),
                kind: "command".into(),
                op: Some(format!("op{i}")),
                args: Some(serde_json::json!({"i": i})),
                outcome: "ok".into(),
                ok: true,
            })
            .unwrap();
        }
        let rows = s.audit(2).unwrap();
        assert_eq!(rows.len(), 2);
        assert_eq!(rows[0].op.as_deref(), Some("op2"));
        assert_eq!(rows[0].args, Some(serde_json::json!({"i": 2})));
        assert_eq!(rows[1].time, 2.5);
        let _ = std::fs::remove_dir_all(dir);
    }

    #[test]
    fn programs_are_saved_replaced_listed_and_deleted() {
        let (s, dir) = temp_store();
        let wp = serde_json::json!([{"move":"move_j","target":[0.0]}]);
        let (_, existed) = s.put_program("p1", &wp, 1, "ann").unwrap();
        assert!(!existed);
        let (_, existed) = s.put_program("p1", &wp, 1, "bob").unwrap();
        assert!(existed);
        let list = s.programs().unwrap();
        assert_eq!(list.len(), 1);
        assert_eq!(list[0].updated_by.as_deref(), Some("bob"));
        assert_eq!(s.program("p1").unwrap().1, wp);
        s.delete_program("p1").unwrap();
        assert!(matches!(s.program("p1"), Err(StoreError::NoProgram(_))));
        assert!(matches!(
            s.delete_program("p1"),
            Err(StoreError::NoProgram(_))
        ));
        let _ = std::fs::remove_dir_all(dir);
    }
}
