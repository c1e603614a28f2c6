"""Users and tokens."""

from __future__ import annotations

from datetime import datetime
from typing import Annotated, Literal

from pydantic import AfterValidator, BaseModel, ConfigDict, StringConstraints

from backend.schemas.common import OptionalText500, Role, Strict, clean_text

Username = Annotated[
    str, StringConstraints(min_length=3, max_length=64, pattern=r"^[A-Za-z0-9_.@-]+$")
]
Password = Annotated[
    str, StringConstraints(min_length=8, max_length=128), AfterValidator(clean_text)
]


class UserCreate(Strict):
    username: Username
    password: Password
    role: Role
    full_name: OptionalText500 = ""

    model_config = ConfigDict(
        json_schema_extra={
            "examples": [
                {
                    "username": "t.nguyen",
                    "password": "correct-horse-battery",
                    "role": "therapist",
                    "full_name": "Thanh Nguyen, PT",
                }
            ]
        }
    )


class UserUpdate(Strict):
    password: Password | None = None
    role: Role | None = None
    full_name: OptionalText500 | None = None
    is_active: bool | None = None


class UserOut(BaseModel):
    id: int
    username: str
    full_name: str
    role: Role
    is_active: bool
    created_at: datetime

    model_config = ConfigDict(from_attributes=True)


class Token(BaseModel):
    access_token: str
    token_type: Literal["bearer"]
    expires_in: int

    model_config = ConfigDict(
        json_schema_extra={
            "examples": [
                {"access_token": "eyJhbGciOi...", "token_type": "bearer", "expires_in": 900}
            ]
        }
    )
