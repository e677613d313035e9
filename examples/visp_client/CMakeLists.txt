# The ViSP client of `jaxvs serve`: a simulated eye-in-hand camera (vpSimulatorCamera) servoed
# by the velocities the server returns for the object's keypoints (projected by vpPoint).
#
#   sudo apt-get install libvisp-dev libzmq3-dev nlohmann-json3-dev pkg-config
#   cmake -S examples/visp_client -B build/visp_client && cmake --build build/visp_client
cmake_minimum_required(VERSION 3.16)
project(jaxvs_visp_client CXX)

set(CMAKE_CXX_STANDARD 17)
set(CMAKE_CXX_STANDARD_REQUIRED ON)
if(NOT CMAKE_BUILD_TYPE)
  set(CMAKE_BUILD_TYPE Release)
endif()

find_package(VISP REQUIRED COMPONENTS visp_core visp_robot)
find_package(nlohmann_json 3 REQUIRED)
find_package(PkgConfig REQUIRED)
pkg_check_modules(ZMQ REQUIRED IMPORTED_TARGET libzmq)

add_executable(visp_client visp_client.cpp)
target_include_directories(visp_client PRIVATE ${VISP_INCLUDE_DIRS})
target_link_libraries(visp_client PRIVATE ${VISP_LIBRARIES} PkgConfig::ZMQ nlohmann_json::nlohmann_json)
