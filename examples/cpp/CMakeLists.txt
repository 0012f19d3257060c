# A C++ client of the RICE service's gRPC API (rice.v1.Refiner/RefineStream).
#
#   cmake -S examples/cpp -B build/cpp && cmake --build build/cpp -j2
#   build/cpp/rice_client --target 127.0.0.1:50051 --frame rice_engine/assets/demo --out refined.png
#
# Needs (Debian/Ubuntu): cmake g++ make pkg-config libgrpc++-dev libprotobuf-dev protobuf-compiler
# protobuf-compiler-grpc nlohmann-json3-dev (`make cpp-deps`). The protobuf and gRPC code is generated
# from protos/rice/v1/refiner.proto at build time.
cmake_minimum_required(VERSION 3.18)  # find_program(... REQUIRED)
project(rice_cpp_client LANGUAGES CXX)

set(CMAKE_CXX_STANDARD 17)
set(CMAKE_CXX_STANDARD_REQUIRED ON)
if(NOT CMAKE_BUILD_TYPE)
  set(CMAKE_BUILD_TYPE Release)
endif()

set(RICE_PROTO_DIR "${CMAKE_CURRENT_SOURCE_DIR}/../../protos" CACHE PATH "the folder that holds rice/v1/refiner.proto")
set(RICE_PROTO "${RICE_PROTO_DIR}/rice/v1/refiner.proto")
if(NOT EXISTS "${RICE_PROTO}")
  message(FATAL_ERROR "no ${RICE_PROTO}; set -DRICE_PROTO_DIR=<the repository's protos/ folder>")
endif()

# CMake packages, not pkg-config: grpc++.pc pulls in some 70 abseil .pc files, which makes every
# pkg-config call take seconds
find_package(Protobuf REQUIRED)
find_package(gRPC CONFIG REQUIRED)
find_package(nlohmann_json 3 REQUIRED)
find_program(PROTOC protoc REQUIRED)
find_program(GRPC_CPP_PLUGIN grpc_cpp_plugin REQUIRED)

set(GEN "${CMAKE_CURRENT_BINARY_DIR}/gen")
set(GEN_SRCS "${GEN}/rice/v1/refiner.pb.cc" "${GEN}/rice/v1/refiner.grpc.pb.cc")
set(GEN_HDRS "${GEN}/rice/v1/refiner.pb.h" "${GEN}/rice/v1/refiner.grpc.pb.h")
add_custom_command(
  OUTPUT ${GEN_SRCS} ${GEN_HDRS}
  COMMAND ${CMAKE_COMMAND} -E make_directory "${GEN}"
  COMMAND ${PROTOC} --proto_path=${RICE_PROTO_DIR} --cpp_out=${GEN} --grpc_out=${GEN}
          --plugin=protoc-gen-grpc=${GRPC_CPP_PLUGIN} ${RICE_PROTO}
  DEPENDS "${RICE_PROTO}"
  COMMENT "protoc: C++ and gRPC code from rice/v1/refiner.proto"
  VERBATIM)

add_library(rice_proto STATIC ${GEN_SRCS})
target_include_directories(rice_proto PUBLIC "${GEN}")
target_link_libraries(rice_proto PUBLIC gRPC::grpc++ protobuf::libprotobuf)

add_executable(rice_client rice_client.cpp)
target_link_libraries(rice_client PRIVATE rice_proto nlohmann_json::nlohmann_json)
